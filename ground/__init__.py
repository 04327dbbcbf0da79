"""quadswarm ground package."""
