-- dsmloc schema 1: the embedded schema's tables, in PostgreSQL types, plus the job queue's columns.
CREATE TABLE scenes (
    id TEXT PRIMARY KEY,
    name TEXT NOT NULL,
    created_at DOUBLE PRECISION NOT NULL,
    version BIGINT NOT NULL DEFAULT 0       -- bumped by every frame added or removed; keys the derived index
);
CREATE TABLE frames (
    id BIGSERIAL PRIMARY KEY,
    scene_id TEXT NOT NULL REFERENCES scenes(id) ON DELETE CASCADE,
    uid TEXT NOT NULL UNIQUE,               -- names the frame's object: scenes/<scene>/frames/<uid>.npz
    name TEXT,
    created_at DOUBLE PRECISION NOT NULL,
    pose TEXT NOT NULL,                     -- JSON, as in the embedded store (bit-identical round trip)
    intrinsics TEXT NOT NULL,
    shapes TEXT NOT NULL,
    width INTEGER NOT NULL,
    height INTEGER NOT NULL,
    descriptor BYTEA NOT NULL               -- float32 global descriptor
);
CREATE INDEX frames_scene ON frames (scene_id, id);
CREATE TABLE jobs (
    id TEXT PRIMARY KEY,
    scene_id TEXT NOT NULL REFERENCES scenes(id) ON DELETE CASCADE,
    status TEXT NOT NULL,                   -- queued | running | done | failed | interrupted
    done INTEGER NOT NULL,
    total INTEGER NOT NULL,
    frame_ids TEXT NOT NULL,
    errors TEXT NOT NULL,
    created_at DOUBLE PRECISION NOT NULL,
    updated_at DOUBLE PRECISION NOT NULL,
    params TEXT NOT NULL DEFAULT '{}',      -- the import's form fields (intrinsics, depth_scale, ...)
    upload TEXT,                            -- object key of the uploaded archive
    owner TEXT,                             -- the replica running it
    lease_until DOUBLE PRECISION            -- running and past this: its replica is gone
);
CREATE INDEX jobs_claim ON jobs (status, created_at);
