-- dsmloc schema 5: a query marks the queued frames it retrieved (service/refiner.py: MapRefiner.settle) until
-- the end of its wait, so that whichever replica holds them refines those first and the query, on any replica,
-- can wait for them: its answer is then the settled map's, whichever replica took the uploads and which the query.
ALTER TABLE refinements ADD COLUMN asked_until DOUBLE PRECISION;
