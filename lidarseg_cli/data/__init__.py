"""Batches of point clouds and the loaders that produce them."""
