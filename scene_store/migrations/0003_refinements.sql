-- dsmloc schema 3: frames uploaded one by one wait here for the map's two-sided triangulation
-- (service/refiner.py), so that every replica sees which scenes are being refined and a frame
-- whose replica stopped before refining it is refined by the next one (its lease runs out).
CREATE TABLE refinements (
    frame_id BIGINT PRIMARY KEY REFERENCES frames(id) ON DELETE CASCADE,
    scene_id TEXT NOT NULL REFERENCES scenes(id) ON DELETE CASCADE,
    queued_at DOUBLE PRECISION NOT NULL,
    owner TEXT,                             -- the replica refining it
    lease_until DOUBLE PRECISION            -- owned and past this: its replica is gone
);
CREATE INDEX refinements_scene ON refinements (scene_id);
