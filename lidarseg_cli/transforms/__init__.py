"""Data-side transforms: range-image / frustum projection (``projection``) and grids (``grids``)."""
