"""zswarm leader package."""
