"""GaussianFusion's Dagster definitions: thin assets, resources and automation over the core."""
