-- Sessions idle out: each request of a live session moves last_seen_ms
-- (at most once a minute), and a session unseen for the idle timeout is over.
ALTER TABLE sessions ADD COLUMN last_seen_ms BIGINT NOT NULL DEFAULT 0;

-- A video's playing time, read from its container at import (NULL for a
-- file imported before durations were read, until the portal's start fills it).
ALTER TABLE videos ADD COLUMN duration_ms BIGINT;

-- When the portal first served a participant the page of a video: a rating
-- posted before the video could have played to its end is refused or
-- flagged. The first time counts: rewatching does not move it.
CREATE TABLE video_views (
    participant_token TEXT NOT NULL REFERENCES participants (token),
    condition_id TEXT NOT NULL REFERENCES conditions (id),
    first_served_ms BIGINT NOT NULL,
    PRIMARY KEY (participant_token, condition_id)
);
