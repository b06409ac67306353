-- dsmloc schema 2: how many times a job was claimed, so that a job whose replicas keep dying
-- (a poison archive) is given up after a few tries instead of taking every replica down in turn.
ALTER TABLE jobs ADD COLUMN attempts INTEGER NOT NULL DEFAULT 0;
