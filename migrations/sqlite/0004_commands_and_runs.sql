-- Jobs that run a program instead of polab's agent, runs started outside the queue, and the
-- tokens of single attempts. Kept in step with the other dialect's folder.

-- The program and its arguments, as a JSON array; NULL: polab's agent.
ALTER TABLE jobs ADD COLUMN command TEXT;
-- 1: a run started by POST /api/runs, leased at once to its caller and never claimed.
ALTER TABLE jobs ADD COLUMN external BIGINT NOT NULL DEFAULT 0;
-- The hash of the token that only this attempt may report with, while it runs.
ALTER TABLE executions ADD COLUMN token_hash TEXT;
CREATE UNIQUE INDEX executions_token ON executions (token_hash);
