"""Geometry helpers: transforms, projection, boxes, mesh sampling, Procrustes."""
