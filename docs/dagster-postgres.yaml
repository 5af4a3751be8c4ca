# Dagster instance on PostgreSQL (dagster-postgres): runs, event logs and schedules in one database,
# so that `gaussianfusion materialize`, `dagster dev` and the workers of several machines share them.
# Copy this file to $DAGSTER_HOME/dagster.yaml and set DAGSTER_POSTGRES_URL, e.g.
#   postgresql+psycopg2://gaussianfusion:secret@db.example:5432/dagster
# (+psycopg2: dagster-postgres speaks through psycopg2, and SQLAlchemy 2.1 would pick psycopg 3 for a
# bare postgresql://). MLflow on the same server: MLFLOW_TRACKING_URI=postgresql://…/mlflow (either
# driver). Products stay files under
# GAUSSIANFUSION_PRODUCTS, a filesystem every machine mounts at the same path.
storage:
  postgres:
    postgres_url:
      env: DAGSTER_POSTGRES_URL
telemetry:
  enabled: false
nux:
  enabled: false
