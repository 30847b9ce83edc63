"""An example trajbench plugin: a sample-only predictor and a small trainable one."""
