"""The report's tables, one module per family, each table a function of ``Inputs``
(``paper.inputs``): ``compare`` (Table I, best-of-K), ``latent_size`` (Table II),
``encoders`` (Table III), ``robot``, ``probabilistic``, ``sampling``, ``latent`` (the
latent diagnostics) and ``paired``. ``paper.paper`` lists them in report order."""
