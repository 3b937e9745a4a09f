-- One record per participant and video page: the first serve is the
-- watch-time rule's clock (rewatching does not move it); the last serve and
-- the number of serves say how the participant came back to it. Only the
-- page is counted: the video file's requests (ranges included) write nothing.
ALTER TABLE video_views ADD COLUMN last_served_ms BIGINT;
ALTER TABLE video_views ADD COLUMN serves BIGINT NOT NULL DEFAULT 1;
UPDATE video_views SET last_served_ms = first_served_ms;
