# Dagster instance configuration, copied into $DAGSTER_HOME by the Makefile and the CLI.
# Storage: SQLite under $DAGSTER_HOME (Dagster's default). Runs: in-process launcher, default
# coordinator. For more than one machine, point `storage` at PostgreSQL (dagster-postgres).
telemetry:
  enabled: false
nux:
  enabled: false
