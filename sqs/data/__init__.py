"""Readers, synthetic scenes, depth projection, zarr shards and loaders."""
