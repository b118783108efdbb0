-- Each series summarised in blocks of 16 consecutive positions (block = idx / 16), rebuilt at
-- ingest for every block a batch touches: a chart over long series reads up to 16 times fewer
-- rows. Kept in step with migrations/postgres/ (only SQLite's clustered table differs).

CREATE TABLE point_blocks (
    execution_id BIGINT NOT NULL REFERENCES executions (id),
    name TEXT NOT NULL,
    block BIGINT NOT NULL,
    -- The points in the block, the sum, smallest and largest of their values.
    n BIGINT NOT NULL,
    total DOUBLE PRECISION NOT NULL,
    lo DOUBLE PRECISION NOT NULL,
    hi DOUBLE PRECISION NOT NULL,
    -- Where the block starts on each x axis.
    idx BIGINT NOT NULL,
    step BIGINT NOT NULL,
    wall_time DOUBLE PRECISION NOT NULL,
    PRIMARY KEY (execution_id, name, block)
) WITHOUT ROWID;

INSERT INTO point_blocks (execution_id, name, block, n, total, lo, hi, idx, step, wall_time)
SELECT execution_id, name, idx / 16, COUNT(*), SUM(value), MIN(value), MAX(value), MIN(idx),
    MIN(step), MIN(wall_time)
FROM points
GROUP BY execution_id, name, idx / 16;
