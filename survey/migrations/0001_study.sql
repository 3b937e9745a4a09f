-- Tether's user study. Portable SQL: the same file runs on SQLite and
-- PostgreSQL (text ids made in Rust, BIGINT for every integer and every
-- timestamp, in milliseconds since the Unix epoch).

-- The portal's one administrator (id is always 1).
CREATE TABLE admin (
    id BIGINT PRIMARY KEY CHECK (id = 1),
    password_hash TEXT NOT NULL,
    created_ms BIGINT NOT NULL
);

-- Admin sessions, keyed by the SHA-256 of the cookie's token (a stolen
-- database gives no usable cookie). Each carries the CSRF token of its forms.
CREATE TABLE sessions (
    token_sha256 TEXT PRIMARY KEY,
    csrf TEXT NOT NULL,
    created_ms BIGINT NOT NULL,
    expires_ms BIGINT NOT NULL
);

-- Videos, content-addressed: the file is stored as <sha256>.<ext>.
CREATE TABLE videos (
    sha256 TEXT PRIMARY KEY,
    media_type TEXT NOT NULL CHECK (media_type IN ('video/mp4', 'video/webm')),
    bytes BIGINT NOT NULL,
    original_name TEXT NOT NULL,
    uploaded_ms BIGINT NOT NULL
);

CREATE TABLE studies (
    id TEXT PRIMARY KEY,
    name TEXT NOT NULL,
    seed BIGINT NOT NULL,
    baseline TEXT NOT NULL,
    attention_check BOOLEAN NOT NULL,
    created_ms BIGINT NOT NULL
);

-- One video of a study: a method driving a scenario. `position` is the
-- condition's index in the counterbalancing design.
CREATE TABLE conditions (
    id TEXT PRIMARY KEY,
    study_id TEXT NOT NULL REFERENCES studies (id),
    position BIGINT NOT NULL,
    method TEXT NOT NULL,
    scenario TEXT NOT NULL,
    video_sha256 TEXT NOT NULL REFERENCES videos (sha256),
    UNIQUE (study_id, position),
    UNIQUE (study_id, method, scenario)
);

-- A participant is an unguessable link. `number` picks the design's row;
-- `order_json` records the presentation order (condition ids) they saw.
CREATE TABLE participants (
    token TEXT PRIMARY KEY,
    study_id TEXT NOT NULL REFERENCES studies (id),
    number BIGINT NOT NULL,
    csrf TEXT NOT NULL,
    order_json TEXT NOT NULL,
    created_ms BIGINT NOT NULL,
    consented_ms BIGINT,
    completed_ms BIGINT,
    UNIQUE (study_id, number)
);

-- One rating per participant, video and item: the primary key is the
-- constraint. A resubmission before completion updates the row (updated_ms,
-- revisions); it never adds one.
CREATE TABLE ratings (
    participant_token TEXT NOT NULL REFERENCES participants (token),
    condition_id TEXT NOT NULL REFERENCES conditions (id),
    item TEXT NOT NULL,
    rating BIGINT NOT NULL CHECK (rating BETWEEN 1 AND 5),
    order_position BIGINT NOT NULL,
    first_ms BIGINT NOT NULL,
    updated_ms BIGINT NOT NULL,
    revisions BIGINT NOT NULL,
    PRIMARY KEY (participant_token, condition_id, item)
);

CREATE INDEX ratings_by_condition ON ratings (condition_id);
CREATE INDEX participants_by_study ON participants (study_id);
