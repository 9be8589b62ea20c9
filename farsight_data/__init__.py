"""FarSight data: long-range metric depth datasets from cities, and depth models trained on them."""

__version__ = "0.1.0"
