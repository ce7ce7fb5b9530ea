-- Two databases on one PostgreSQL: the service's state (`condt`, made by POSTGRES_DB) and
-- MLflow's tracking store (`mlflow`). They must not share one: both have a table named `runs`.
CREATE DATABASE mlflow OWNER condt;
