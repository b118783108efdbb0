-- Each long series (256 points or more) packed into at most 1024 cells of equal width in
-- environment steps (crates/server/src/store/sketch.rs), kept up to date at ingest: a chart over
-- many long series reads one row per series. The store sketches the long series that migrations
-- left without one when it opens. Kept in step with migrations/postgres/ (only the byte type and
-- SQLite's clustered table differ).

CREATE TABLE series_sketches (
    execution_id BIGINT NOT NULL REFERENCES executions (id),
    name TEXT NOT NULL,
    -- The steps each cell spans, a power of two.
    width BIGINT NOT NULL,
    -- Per cell six little-endian 8-byte numbers: count, sum, min, max (floats), first and last
    -- step (integers); a count of 0 is an empty cell.
    cells BLOB NOT NULL,
    PRIMARY KEY (execution_id, name)
) WITHOUT ROWID;
