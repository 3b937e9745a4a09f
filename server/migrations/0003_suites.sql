-- Transfer suites (`sim_worker eval --suite ... --out DIR`): one row per
-- suite directory; each condition's evaluation is a run of its own,
-- `SUITE.CONDITION`, in `runs`.
CREATE TABLE suites (
    name TEXT PRIMARY KEY,
    reference TEXT NOT NULL,
    -- The conditions in the suite's order, comma-separated.
    conditions TEXT NOT NULL,
    dir TEXT NOT NULL,
    -- suite.json as written.
    manifest TEXT NOT NULL,
    created_ms BIGINT NOT NULL,
    updated_ms BIGINT NOT NULL
);
