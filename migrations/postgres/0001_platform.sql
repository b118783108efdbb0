-- The experiment platform: experiments, their jobs (the queue), executions (one per attempt),
-- metrics and events, and API tokens. Times are Unix milliseconds; JSON is stored as text so
-- that both stores read it alike. Keep migrations/sqlite/ in step with this file.

CREATE TABLE experiments (
    id BIGSERIAL PRIMARY KEY,
    name TEXT NOT NULL,
    spec TEXT NOT NULL,
    created_at BIGINT NOT NULL
);

CREATE TABLE experiment_tags (
    experiment_id BIGINT NOT NULL REFERENCES experiments (id),
    tag TEXT NOT NULL,
    PRIMARY KEY (experiment_id, tag)
);

CREATE TABLE jobs (
    id BIGSERIAL PRIMARY KEY,
    experiment_id BIGINT NOT NULL REFERENCES experiments (id),
    state TEXT NOT NULL,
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

CREATE INDEX jobs_queue ON jobs (state, priority DESC, id);
CREATE INDEX jobs_experiment ON jobs (experiment_id, state);

-- Every leaf of a job's resolved configuration, so that any hyperparameter filters alike on
-- both stores.
CREATE TABLE job_params (
    job_id BIGINT NOT NULL REFERENCES jobs (id),
    path TEXT NOT NULL,
    value TEXT NOT NULL,
    PRIMARY KEY (job_id, path)
);

CREATE INDEX job_params_lookup ON job_params (path, value);

CREATE TABLE executions (
    id BIGSERIAL PRIMARY KEY,
    job_id BIGINT NOT NULL REFERENCES jobs (id),
    experiment_id BIGINT NOT NULL REFERENCES experiments (id),
    attempt BIGINT NOT NULL,
    state TEXT NOT NULL,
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

CREATE INDEX executions_experiment ON executions (experiment_id);

-- The batches received, so that a batch sent again is stored once.
CREATE TABLE batches (
    execution_id BIGINT NOT NULL REFERENCES executions (id),
    seq BIGINT NOT NULL,
    PRIMARY KEY (execution_id, seq)
);

CREATE TABLE points (
    execution_id BIGINT NOT NULL REFERENCES executions (id),
    name TEXT NOT NULL,
    idx BIGINT NOT NULL,
    step BIGINT NOT NULL,
    wall_time DOUBLE PRECISION NOT NULL,
    value DOUBLE PRECISION NOT NULL,
    PRIMARY KEY (execution_id, name, idx)
);

CREATE TABLE events (
    execution_id BIGINT NOT NULL REFERENCES executions (id),
    seq BIGINT NOT NULL,
    pos BIGINT NOT NULL,
    body TEXT NOT NULL,
    PRIMARY KEY (execution_id, seq, pos)
);

-- API tokens, by the SHA-256 of their secret.
CREATE TABLE tokens (
    id BIGSERIAL PRIMARY KEY,
    hash TEXT NOT NULL UNIQUE,
    role TEXT NOT NULL,
    name TEXT NOT NULL,
    created_at BIGINT NOT NULL
);
