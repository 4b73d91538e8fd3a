"""Streaming input and output for long videos: frame sources read lazily, a chunked on-disk
store of per-frame outputs, TUM trajectories, the point cloud built from the store, and exports
(PLY, GLB, COLMAP text); :mod:`xsv_jax.io.view` is the live 3-D view in a browser (viser)."""

from xsv_jax.io.sources import Frame, Source, open_source
from xsv_jax.io.store import ChunkWriter, iter_chunks, load_store, read_frames, read_manifest

__all__ = ["ChunkWriter", "Frame", "Source", "iter_chunks", "load_store", "open_source", "read_frames",
           "read_manifest"]
