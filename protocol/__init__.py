"""quadswarm protocol package."""
