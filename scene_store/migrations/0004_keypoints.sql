-- dsmloc schema 4: each scene's keypoint layer (pipeline/sparse.py: KEYPOINT_KINDS), chosen when it is
-- created and fixed afterwards: its frames and its queries are extracted with it. Every scene made
-- before there was a choice used SIFT.
ALTER TABLE scenes ADD COLUMN keypoints TEXT NOT NULL DEFAULT 'sift';
