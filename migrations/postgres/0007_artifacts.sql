-- What a run leaves besides metrics: its checkpoints (the whole state a job resumes from, on any
-- machine) and its policies (the actor and the configuration that builds it), as objects in the
-- artifact store (crates/server/src/artifacts.rs). A row is written once its object is whole and
-- its checksum verified, by the attempt that held the job's lease. Kept in step with
-- migrations/sqlite/.

CREATE TABLE artifacts (
    id BIGSERIAL PRIMARY KEY,
    job_id BIGINT NOT NULL REFERENCES jobs (id),
    execution_id BIGINT NOT NULL REFERENCES executions (id),
    attempt BIGINT NOT NULL,
    -- 'checkpoint' or 'policy'.
    kind TEXT NOT NULL,
    -- The environment step the run had reached.
    step BIGINT NOT NULL,
    -- Where the object is, relative to the store's root.
    object_key TEXT NOT NULL UNIQUE,
    size BIGINT NOT NULL,
    -- Hex SHA-256 of the object's bytes, as received.
    sha256 TEXT NOT NULL,
    created_at BIGINT NOT NULL
);

CREATE INDEX artifacts_job ON artifacts (job_id, kind, step);
CREATE INDEX artifacts_execution ON artifacts (execution_id);
