-- Tether's run store: training and evaluation runs indexed for the operator
-- dashboard. Portable SQL (SQLite and PostgreSQL), in the portal's database
-- beside the study's tables; its own migrations table (_tether_runs_migrations).

-- One row per run directory (training: run.json/config.toml/metrics.jsonl;
-- evaluation: eval.json/episodes.jsonl/signals.jsonl).
CREATE TABLE runs (
    name TEXT PRIMARY KEY,
    kind TEXT NOT NULL CHECK (kind IN ('train', 'eval')),
    method TEXT NOT NULL,
    expert TEXT NOT NULL,
    -- in-process, zenoh (a hub fed by remote sim workers) or files.
    source TEXT NOT NULL,
    dir TEXT NOT NULL,
    -- run.json or eval.json as written.
    manifest TEXT NOT NULL,
    -- config.toml of a training run ('' for an evaluation).
    config TEXT NOT NULL,
    finished BIGINT NOT NULL,
    created_ms BIGINT NOT NULL,
    updated_ms BIGINT NOT NULL
);

-- A training run's monitoring records (metrics.jsonl lines), one per window.
CREATE TABLE train_metrics (
    run TEXT NOT NULL REFERENCES runs (name) ON DELETE CASCADE,
    updates BIGINT NOT NULL,
    env_steps BIGINT NOT NULL,
    record TEXT NOT NULL,
    PRIMARY KEY (run, updates)
);

-- Exported models of a run (model.onnx, the hub's published versions).
CREATE TABLE model_versions (
    run TEXT NOT NULL REFERENCES runs (name) ON DELETE CASCADE,
    label TEXT NOT NULL,
    path TEXT NOT NULL,
    sha256 TEXT NOT NULL,
    bytes BIGINT NOT NULL,
    modified_ms BIGINT NOT NULL,
    PRIMARY KEY (run, label)
);

-- An evaluation's episodes, one row per method and episode (Table I's inputs).
CREATE TABLE eval_episodes (
    run TEXT NOT NULL REFERENCES runs (name) ON DELETE CASCADE,
    method TEXT NOT NULL,
    episode BIGINT NOT NULL,
    seed BIGINT NOT NULL,
    scenario TEXT NOT NULL,
    outcome TEXT NOT NULL,
    steps BIGINT NOT NULL,
    proximity_pct DOUBLE PRECISION NOT NULL,
    stuck_steps BIGINT NOT NULL,
    stuck_pct DOUBLE PRECISION NOT NULL,
    rmse DOUBLE PRECISION NOT NULL,
    collisions BIGINT NOT NULL,
    replans BIGINT NOT NULL,
    episode_return DOUBLE PRECISION NOT NULL,
    path_length DOUBLE PRECISION NOT NULL,
    PRIMARY KEY (run, method, episode)
);

-- The 0.5 s signals of an evaluation (Fig. 6's distances come from here).
CREATE TABLE eval_signals (
    run TEXT NOT NULL REFERENCES runs (name) ON DELETE CASCADE,
    method TEXT NOT NULL,
    episode BIGINT NOT NULL,
    step BIGINT NOT NULL,
    t DOUBLE PRECISION NOT NULL,
    min_range DOUBLE PRECISION NOT NULL,
    clearance DOUBLE PRECISION NOT NULL,
    v DOUBLE PRECISION NOT NULL,
    w DOUBLE PRECISION NOT NULL,
    cmd_v DOUBLE PRECISION NOT NULL,
    cmd_w DOUBLE PRECISION NOT NULL,
    expert_v DOUBLE PRECISION NOT NULL,
    expert_w DOUBLE PRECISION NOT NULL,
    stuck BIGINT NOT NULL,
    PRIMARY KEY (run, method, episode, step)
);

-- How far each tailed file (a training run's metrics.jsonl) has been read.
CREATE TABLE ingest_offsets (
    path TEXT PRIMARY KEY,
    offset_bytes BIGINT NOT NULL,
    -- The eval.json's created_ms an evaluation was indexed from.
    stamp BIGINT NOT NULL
);
