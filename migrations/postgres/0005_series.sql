-- Each series of an execution summarised in one row, kept up to date at ingest: its count, sum
-- and extremes and its last point. Executions filter and sort by these figures (`metric.SPEC`),
-- and summary tables read them, without touching the points. Kept in step with
-- migrations/sqlite/ (only SQLite's clustered table differs).

CREATE TABLE series (
    execution_id BIGINT NOT NULL REFERENCES executions (id),
    name TEXT NOT NULL,
    n BIGINT NOT NULL,
    total DOUBLE PRECISION NOT NULL,
    lo DOUBLE PRECISION NOT NULL,
    hi DOUBLE PRECISION NOT NULL,
    -- The point with the largest position.
    last_idx BIGINT NOT NULL,
    last_step BIGINT NOT NULL,
    last_wall_time DOUBLE PRECISION NOT NULL,
    last_value DOUBLE PRECISION NOT NULL,
    PRIMARY KEY (execution_id, name)
);

-- "The best runs by final test return" over every execution.
CREATE INDEX series_by_last_value ON series (name, last_value);

INSERT INTO series (execution_id, name, n, total, lo, hi, last_idx, last_step, last_wall_time,
    last_value)
SELECT b.execution_id, b.name, SUM(b.n), SUM(b.total), MIN(b.lo), MAX(b.hi), l.idx, l.step,
    l.wall_time, l.value
FROM point_blocks b
JOIN points l ON l.execution_id = b.execution_id AND l.name = b.name
    AND l.idx = (SELECT MAX(q.idx) FROM points q
                 WHERE q.execution_id = b.execution_id AND q.name = b.name)
GROUP BY b.execution_id, b.name, l.idx, l.step, l.wall_time, l.value;
