"""trajbench.datasets"""

# What the data pipeline makes of the raw files, as a number every result and checkpoint
# records (``provenance()["data_pipeline"]``), so a table can tell rows made before a fix
# that changes model inputs. A record without it predates the versioning: version 1.
#   1: displacements subtracted from the float32 positions (graphs differ from upstream's
#      where agents move together).
#   2: displacements subtracted in float64, then cast to float32, as upstream (issue 14).
PIPELINE_VERSION = 2
