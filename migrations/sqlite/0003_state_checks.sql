-- The states a job and an execution may be in, as polab_api's JobState and ExecutionState name
-- them: the store refuses any other text. Kept in step with migrations/postgres/.
--
-- SQLite adds a CHECK only by rebuilding the table. sqlx runs this in a transaction, where
-- foreign keys cannot be switched off, so they are deferred to the commit instead: each table
-- is copied aside, dropped (which leaves the rows that reference it dangling for a moment),
-- made again with the constraint and filled back with the same ids, which answers every
-- dangling reference before the commit checks them.

PRAGMA defer_foreign_keys = ON;

CREATE TEMP TABLE jobs_copy AS SELECT * FROM jobs;
DROP TABLE jobs;

CREATE TABLE jobs (
    id INTEGER PRIMARY KEY,
    experiment_id BIGINT NOT NULL REFERENCES experiments (id),
    state TEXT NOT NULL
        CHECK (state IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    priority BIGINT NOT NULL,
    attempt BIGINT NOT NULL DEFAULT 0,
    expired BIGINT NOT NULL DEFAULT 0,
    max_attempts BIGINT NOT NULL,
    cancel_requested BIGINT NOT NULL DEFAULT 0,
    pin_image TEXT,
    pin_version TEXT,
    env TEXT NOT NULL,
    encoder TEXT NOT NULL,
    seed BIGINT NOT NULL,
    params TEXT NOT NULL,
    config TEXT NOT NULL,
    worker TEXT,
    lease_until BIGINT,
    error TEXT,
    created_at BIGINT NOT NULL,
    updated_at BIGINT NOT NULL
);

INSERT INTO jobs (id, experiment_id, state, priority, attempt, expired, max_attempts,
    cancel_requested, pin_image, pin_version, env, encoder, seed, params, config, worker,
    lease_until, error, created_at, updated_at)
SELECT id, experiment_id, state, priority, attempt, expired, max_attempts, cancel_requested,
    pin_image, pin_version, env, encoder, seed, params, config, worker, lease_until, error,
    created_at, updated_at
FROM jobs_copy;

DROP TABLE jobs_copy;
CREATE INDEX jobs_queue ON jobs (state, priority DESC, id);
CREATE INDEX jobs_experiment ON jobs (experiment_id, state);

CREATE TEMP TABLE executions_copy AS SELECT * FROM executions;
DROP TABLE executions;

CREATE TABLE executions (
    id INTEGER PRIMARY KEY,
    job_id BIGINT NOT NULL REFERENCES jobs (id),
    experiment_id BIGINT NOT NULL REFERENCES experiments (id),
    attempt BIGINT NOT NULL,
    state TEXT NOT NULL
        CHECK (state IN ('running', 'succeeded', 'failed', 'lost', 'released', 'cancelled')),
    worker TEXT NOT NULL,
    version TEXT NOT NULL,
    image TEXT,
    env TEXT NOT NULL,
    encoder TEXT NOT NULL,
    seed BIGINT NOT NULL,
    started_at BIGINT NOT NULL,
    ended_at BIGINT,
    error TEXT,
    UNIQUE (job_id, attempt)
);

INSERT INTO executions (id, job_id, experiment_id, attempt, state, worker, version, image, env,
    encoder, seed, started_at, ended_at, error)
SELECT id, job_id, experiment_id, attempt, state, worker, version, image, env, encoder, seed,
    started_at, ended_at, error
FROM executions_copy;

DROP TABLE executions_copy;
CREATE INDEX executions_experiment ON executions (experiment_id);
