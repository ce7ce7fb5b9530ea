-- the service's tables at commit 75ce841 (migration revision 0001), postgresql; made by make_schemas.py
CREATE TABLE meta (
	key VARCHAR(64) NOT NULL, 
	value TEXT NOT NULL, 
	PRIMARY KEY (key)
);
CREATE TABLE sweeps (
	id SERIAL NOT NULL, 
	name VARCHAR(200) NOT NULL, 
	created_at TIMESTAMP WITHOUT TIME ZONE NOT NULL, 
	fidelity VARCHAR(16) NOT NULL, 
	variants JSON NOT NULL, 
	datasets JSON NOT NULL, 
	seeds JSON NOT NULL, 
	config JSON NOT NULL, 
	cancelled_at TIMESTAMP WITHOUT TIME ZONE, 
	PRIMARY KEY (id)
);
CREATE TABLE runs (
	id SERIAL NOT NULL, 
	sweep_id INTEGER NOT NULL, 
	variant VARCHAR(32) NOT NULL, 
	dataset VARCHAR(64) NOT NULL, 
	seed INTEGER NOT NULL, 
	status VARCHAR(16) NOT NULL, 
	config JSON NOT NULL, 
	resolved_config JSON, 
	step INTEGER NOT NULL, 
	total_steps INTEGER, 
	latest_metrics JSON NOT NULL, 
	error TEXT, 
	error_detail TEXT, 
	checkpoint_dir TEXT NOT NULL, 
	mlflow_run_id VARCHAR(64), 
	actor_name VARCHAR(128), 
	attempts INTEGER NOT NULL, 
	failures INTEGER NOT NULL, 
	resumed_from_step INTEGER, 
	worker JSON, 
	cancel_requested BOOLEAN NOT NULL, 
	dataset_source VARCHAR(256), 
	eval_history JSON, 
	normalized_history JSON, 
	total_seconds FLOAT, 
	embeddings JSON, 
	created_at TIMESTAMP WITHOUT TIME ZONE NOT NULL, 
	started_at TIMESTAMP WITHOUT TIME ZONE, 
	finished_at TIMESTAMP WITHOUT TIME ZONE, 
	version INTEGER NOT NULL, 
	PRIMARY KEY (id), 
	FOREIGN KEY(sweep_id) REFERENCES sweeps (id)
);
CREATE INDEX ix_runs_status ON runs (status);
CREATE INDEX ix_runs_sweep_id ON runs (sweep_id);
