"""quadswarm sitl package."""
