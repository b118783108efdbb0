-- The states a job and an execution may be in, as polab_api's JobState and ExecutionState name
-- them: the store refuses any other text. Kept in step with migrations/sqlite/.

ALTER TABLE jobs ADD CONSTRAINT jobs_state
    CHECK (state IN ('queued', 'running', 'succeeded', 'failed', 'cancelled'));

ALTER TABLE executions ADD CONSTRAINT executions_state
    CHECK (state IN ('running', 'succeeded', 'failed', 'lost', 'released', 'cancelled'));
