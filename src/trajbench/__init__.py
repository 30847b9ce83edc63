"""trajbench: a reproducibility and benchmark harness for pedestrian trajectory predictors."""

__version__ = "0.1.0"
