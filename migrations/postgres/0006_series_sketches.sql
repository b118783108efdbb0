-- Each long series (256 points or more) packed into at most 1024 cells of equal width in
-- environment steps (crates/server/src/store/sketch.rs), kept up to date at ingest: a chart over
-- many long series reads one row per series. The store sketches the long series that migrations
-- left without one when it opens. Kept in step with migrations/sqlite/ (only the byte type,
-- its storage and SQLite's clustered table differ).

CREATE TABLE series_sketches (
    execution_id BIGINT NOT NULL REFERENCES executions (id),
    name TEXT NOT NULL,
    -- The steps each cell spans, a power of two.
    width BIGINT NOT NULL,
    -- Per cell six little-endian 8-byte numbers: count, sum, min, max (floats), first and last
    -- step (integers); a count of 0 is an empty cell.
    cells BYTEA NOT NULL,
    PRIMARY KEY (execution_id, name)
);

-- Rewritten at each batch and read whole by charts: stored out of line but not compressed, so
-- that neither pays for compression.
ALTER TABLE series_sketches ALTER COLUMN cells SET STORAGE EXTERNAL;
