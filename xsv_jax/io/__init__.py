"""Streaming input and output for long videos: frame sources read lazily, a chunked on-disk
store of per-frame outputs, TUM trajectories, the point cloud built from the store, and exports
(PLY, GLB, COLMAP text, depth PNG16; :mod:`xsv_jax.io.select` chooses the points);
:mod:`xsv_jax.io.view` is the live 3-D view in a browser (viser)."""

from xsv_jax.io.pointcloud import point_cloud, read_ply, store_point_cloud, write_ply
from xsv_jax.io.select import PointSelection, write_depth_pngs
from xsv_jax.io.sources import Frame, Source, open_source
from xsv_jax.io.store import ChunkWriter, iter_chunks, load_store, read_frames, read_manifest

__all__ = [
    "ChunkWriter",
    "Frame",
    "PointSelection",
    "Source",
    "iter_chunks",
    "load_store",
    "open_source",
    "point_cloud",
    "read_frames",
    "read_manifest",
    "read_ply",
    "store_point_cloud",
    "write_depth_pngs",
    "write_ply",
]
