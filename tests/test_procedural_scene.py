"""xsv_jax.scene's procedural scenes: determinism, exact geometry, free space, the trajectory
kinds, lazy streaming, and the fixed scene's outputs left as they were."""

from __future__ import annotations

import dataclasses
import tracemalloc
from functools import lru_cache

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from xsv_jax import geometry as geo
from xsv_jax.scene import TRAJECTORIES, ProceduralScene, procedural_frames, procedural_scene, synthetic_scene
from xsv_jax.scenes.layout import Box, Cylinder, Panel, Sphere
from xsv_jax.scenes.shading import albedo

_SETTINGS = dict(derandomize=True, deadline=None)
SEEDS = st.integers(0, 10_000)
KINDS = st.sampled_from(TRAJECTORIES)
SIZES = st.sampled_from([(14, 14), (28, 42), (42, 28)])


@lru_cache(maxsize=None)
def _scene(seed: int, kind: str = "walk", rooms: int | None = None) -> ProceduralScene:
    return ProceduralScene.from_seed(seed, kind, rooms)


def _centers(ext: np.ndarray) -> np.ndarray:
    ext = np.asarray(ext, np.float64)
    return -np.einsum("...ji,...j->...i", ext[..., :3], ext[..., 3])


def _forward(ext: np.ndarray) -> np.ndarray:
    """World viewing direction (camera +z) of extrinsics [..., 3, 4]."""
    return np.asarray(ext, np.float64)[..., 2, :3]


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cos = np.sum(a * b, axis=-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.rad2deg(np.arccos(np.clip(cos, -1, 1)))


# ----------------------------------------------------------------------------- determinism


@settings(max_examples=3, **_SETTINGS)
@given(seed=SEEDS, kind=KINDS)
def test_same_seed_same_arrays_other_seed_other_scene(seed, kind):
    a = ProceduralScene.from_seed(seed, kind).sequence(3, (14, 28))
    b = procedural_scene(seed, 3, (14, 28), kind)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    other = procedural_scene(seed + 1, 3, (14, 28), kind)
    assert not np.array_equal(other["images"], a["images"])
    assert _scene(seed + 1).layout.rooms != _scene(seed).layout.rooms  # another layout, not only colours


def test_layouts_vary_and_hold_every_object_kind():
    scenes = [_scene(seed) for seed in range(6)]
    sizes = {tuple(np.round(np.subtract(r.hi, r.lo), 3)) for s in scenes for r in s.layout.rooms}
    assert len(sizes) == sum(len(s.layout.rooms) for s in scenes)  # every room its own size
    assert {len(s.layout.rooms) for s in scenes} == {2, 3}
    assert {len(_scene(0, rooms=r).layout.rooms) for r in (1, 2, 3)} == {1, 2, 3}
    kinds = {type(o) for s in scenes for o in s.layout.objects}
    assert kinds == {Box, Sphere, Cylinder, Panel}
    assert all(len(s.layout.objects) >= 3 * len(s.layout.rooms) for s in scenes)
    assert any(o.hi[1] - o.lo[1] <= 0.05 for s in scenes for o in s.layout.objects if isinstance(o, Box))  # tables
    for s in scenes:  # a doorway joins consecutive rooms, inside the wall they share
        for k, door in enumerate(s.layout.doors):
            a, b = s.layout.rooms[k], s.layout.rooms[k + 1]
            assert door.rooms == (k, k + 1)
            wall_a = a.hi[door.axis] if door.sign > 0 else a.lo[door.axis]
            wall_b = b.lo[door.axis] if door.sign > 0 else b.hi[door.axis]
            assert wall_a == wall_b == door.coord
            lat = door.lateral
            assert max(a.lo[lat], b.lo[lat]) < door.lo[lat] < door.hi[lat] < min(a.hi[lat], b.hi[lat])
    lights = [s.lighting for s in scenes]
    assert len({tuple(np.round(li.direction, 6)) for li in lights}) == len(lights)
    assert len({round(float(li.ambient[0]), 6) for li in lights}) == len(lights)


def test_the_walk_sees_through_a_doorway_into_the_next_room():
    scene = _scene(0, "walk", 2)
    frames = scene.sequence(12, (28, 42))
    seen = []
    for i in range(12):
        cam = _centers(frames["extrinsic"][i])
        pts = frames["points"][i].reshape(-1, 3).astype(np.float64)
        inward = pts + 0.01 * (cam - pts) / np.linalg.norm(cam - pts, axis=-1, keepdims=True)
        rooms = scene.room_of(inward)
        assert np.all(rooms >= 0)
        seen.append((int(scene.room_of(cam[None])[0]), set(rooms.tolist())))
    assert any(own == 0 and 1 in other for own, other in seen)  # from room 0, part of room 1 through the door
    assert seen[0][0] == 0 and seen[-1][0] == 1  # and the camera walks into it


# ----------------------------------------------------------------------------- exact geometry


@settings(max_examples=4, **_SETTINGS)
@given(seed=SEEDS, kind=KINDS, hw=SIZES)
def test_points_are_the_centre_plus_depth_times_the_pixel_ray(seed, kind, hw):
    out = _scene(seed, kind).sequence(3, hw, span=16)
    height, width = hw
    ext, k = out["extrinsic"].astype(np.float64), out["intrinsic"].astype(np.float64)
    np.testing.assert_array_equal(out["extrinsic"][0], np.eye(3, 4, dtype=np.float32))
    rot = ext[:, :, :3]
    np.testing.assert_allclose(rot @ np.swapaxes(rot, 1, 2), np.broadcast_to(np.eye(3), rot.shape), atol=1e-6)
    np.testing.assert_allclose(k[:, 0, 2], width / 2)
    np.testing.assert_allclose(k[:, 1, 2], height / 2)
    v, u = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    pix = np.stack([u, v, np.ones_like(u)], axis=-1).astype(np.float64)
    ray_cam = pix @ np.linalg.inv(k[0]).T  # [H, W, 3], z = 1
    ray_world = np.einsum("sji,hwj->shwi", rot, ray_cam)
    expect = _centers(ext)[:, None, None] + out["depth"][..., None].astype(np.float64) * ray_world
    scale = np.linalg.norm(expect - _centers(ext)[:, None, None], axis=-1, keepdims=True)
    assert np.max(np.abs(expect - out["points"]) / scale) < 3e-6
    unproj = geo.unproject_depth_map_to_point_map_np(out["depth"][..., None], out["extrinsic"], out["intrinsic"])
    assert np.max(np.abs(unproj - out["points"]) / scale) < 3e-6


def _reprojection(scene, out, i, j):
    """Points X of frame i seen by frame j, against frame j's own points around X's projection.

    Where the 4 pixels around the projection (u, v) hold coplanar points (one flat surface; the
    points from frame j's depth and camera), the ray of (u, v) from camera j meets their plane at
    X itself. Returns (distance from X relative
    to its depth [M], that ray's depth over X's camera-j depth [M], fraction of frame i visible).
    """
    height, width = out["depth"].shape[1:]
    x = out["points"][i].reshape(-1, 3).astype(np.float64)
    ext, k = out["extrinsic"][j].astype(np.float64), out["intrinsic"][j].astype(np.float64)
    cj = _centers(ext)
    t = scene.cast(np.broadcast_to(cj, x.shape), x - cj)  # 1 where the point is the first hit from c_j
    assert np.all(t <= 1 + 1e-5)  # no ray passes through a surface point without hitting it
    cam = x @ ext[:, :3].T + ext[:, 3]
    u = cam[:, 0] / cam[:, 2] * k[0, 0] + k[0, 2]
    v = cam[:, 1] / cam[:, 2] * k[1, 1] + k[1, 2]
    visible = (np.abs(t - 1) < 1e-5) & (cam[:, 2] > 0) & (u >= 0) & (u < width - 1) & (v >= 0) & (v < height - 1)
    u, v, x, z = u[visible], v[visible], x[visible], cam[visible, 2]
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    # frame j's surface from its own depth and camera: the point of pixel (c, r) is c_j + depth * ray
    dep = out["depth"][j].astype(np.float64)

    def unproject(col, row):
        pix = np.stack([col, row, np.ones_like(col)], axis=-1).astype(np.float64)
        return cj + dep[row, col][:, None] * (pix @ np.linalg.inv(k).T @ ext[:, :3])

    a, b, c, d = unproject(u0, v0), unproject(u0 + 1, v0), unproject(u0, v0 + 1), unproject(u0 + 1, v0 + 1)
    normal = np.cross(b - a, c - a)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    flat = np.abs(np.sum(normal * (d - a), axis=-1)) < 1e-4 * z
    ray = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(k).T @ ext[:, :3]  # world, camera z = 1
    s = np.sum(normal * (a - cj), axis=-1) / np.sum(normal * ray, axis=-1)
    hit = cj + s[:, None] * ray
    err = np.linalg.norm(hit - x, axis=-1) / z
    return err[flat], s[flat] / z[flat], visible.mean()


@settings(max_examples=4, **_SETTINGS)
@given(seed=SEEDS, kind=KINDS)
def test_a_point_seen_in_one_frame_is_the_same_surface_point_in_another(seed, kind):
    scene = _scene(seed, kind)
    out = scene.sequence(3, (28, 42), span=24)
    for i, j in ((0, 1), (1, 0), (1, 2), (2, 1)):
        err, depth_ratio, visible = _reprojection(scene, out, i, j)
        assert visible > 0.02 and len(err) > 20, (i, j, visible, len(err))  # flat surfaces seen by both
        # exact up to float32 rounding of the points and cameras, but at silhouettes (a surface
        # that the 4 pixel centres around the projection miss)
        assert np.median(err) < 1e-6 and np.quantile(err, 0.8) < 1e-5, (i, j, np.median(err), np.quantile(err, 0.8))
        assert np.quantile(np.abs(depth_ratio - 1), 0.8) < 1e-5


def test_a_surface_point_has_the_same_colour_from_every_camera():
    for kind in ("walk", "orbit"):
        scene = _scene(3, kind)
        out = scene.sequence(2, (28, 42), span=12)
        x = out["points"][0].reshape(-1, 3).astype(np.float64)
        for j in range(4, 12, 3):  # cameras far from frame 0
            cj = _centers(scene.pose(j, 12))
            t, rgb = scene.trace(np.broadcast_to(cj, x.shape), x - cj)
            # the same side of the surface (walls have no thickness): a point just off it towards
            # camera 0 is in plain view of camera j too
            c0 = np.zeros(3)
            near = x + 1e-3 * (c0 - x) / np.linalg.norm(c0 - x, axis=-1, keepdims=True)
            seen = (np.abs(t - 1) < 1e-6) & (scene.cast(np.broadcast_to(cj, x.shape), near - cj) > 1 - 1e-9)
            assert seen.mean() > 0.1
            np.testing.assert_allclose(rgb[seen], out["images"][0].reshape(-1, 3)[seen], atol=2e-4)


# ----------------------------------------------------------------------------- free space


@settings(max_examples=6, **_SETTINGS)
@given(seed=SEEDS, kind=KINDS, span=st.integers(6, 80), start=st.integers(0, 5000))
def test_every_pixel_hits_a_surface_and_the_camera_stays_in_free_space(seed, kind, span, start):
    scene = _scene(seed, kind)
    frames = scene.frames((14, 14), span=span, start=start, stride=max(1, span // 5))
    for _, (_, f) in zip(range(6), frames):
        assert np.all(np.isfinite(f["depth"])) and np.all(f["depth"] > 0)
        assert np.all(np.isfinite(f["points"])) and f["images"].min() >= 0 and f["images"].max() <= 1
    centers = np.stack([_centers(scene.pose(i, span)) for i in range(0, 3 * span, max(1, span // 16))])
    assert np.all(scene.is_free(centers, margin=0.2))  # inside the rooms, clear of walls and objects
    assert np.all(scene.room_of(centers) >= 0)
    assert not scene.is_free(np.array([[0.0, -50.0, 0.0]]))[0]  # the check itself refuses outside points
    solid = next(o for o in scene.layout.objects if isinstance(o, (Box, Sphere)))
    inside = (np.add(solid.lo, solid.hi) / 2) if isinstance(solid, Box) else np.array(solid.center)
    w = scene.world_from_scene
    assert not scene.is_free((w[:, :3] @ inside + w[:, 3])[None])[0]


def test_textures_vary_at_fine_and_coarse_scales():
    scene = _scene(4)
    along = np.arange(800) * 0.01  # 8 m at 1 cm
    uv = np.stack([along, 0.37 + 0.31 * along], axis=-1)
    fine, coarse = [], []
    for material in range(scene.geometry.num_materials):
        lum = albedo(scene.materials, np.full(len(uv), material), uv).mean(axis=-1)
        fine.append(np.mean(np.abs(np.diff(lum))))  # grain and fast stripes, centimetres
        coarse.append(lum.reshape(40, 20).mean(axis=1).std())  # noise and checkers over 20 cm windows
    assert min(fine) > 1e-3 and np.median(coarse) > 0.02, (min(fine), np.median(coarse))


def test_images_are_textured_and_lit():
    out = procedural_scene(4, 2, (56, 56), "walk")
    assert out["images"].std() > 0.05
    assert np.unique(np.round(out["images"], 3).reshape(-1, 3), axis=0).shape[0] > 500


# ----------------------------------------------------------------------------- trajectories


@settings(max_examples=3, **_SETTINGS)
@given(seed=SEEDS, span=st.integers(24, 64))
def test_revisit_leaves_the_first_room_and_comes_back_to_its_views(seed, span):
    scene = _scene(seed, "revisit")
    ext = np.stack([scene.pose(i, span) for i in range(2 * span)])
    rooms = scene.room_of(_centers(ext))
    assert rooms[0] == 0 and 1 in rooms[:span]
    first_out = int(np.argmax(rooms == 1))
    back = first_out + int(np.argmax(rooms[first_out:] == 0))
    assert first_out < back < span  # into room 1, then back into room 0 within one loop
    for i in range(3):  # a loop later: the same place looking the same way
        assert np.linalg.norm(_centers(ext[i + span]) - _centers(ext[i])) < 1e-6
        assert _angle_deg(_forward(ext[i + span]), _forward(ext[i])) < 1e-4
    early, late = scene.render(1, (28, 28), span), scene.render(span + 1, (28, 28), span)
    assert np.mean(np.abs(early["images"] - late["images"])) < 1e-3


@settings(max_examples=3, **_SETTINGS)
@given(seed=SEEDS)
def test_fast_turns_turn_by_tens_of_degrees_a_frame_and_the_walk_does_not(seed):
    turns = np.stack([_scene(seed, "fast_turns").pose(i, 64) for i in range(25)])
    walk = np.stack([_scene(seed, "walk").pose(i, 64) for i in range(25)])
    step_turns = _angle_deg(_forward(turns[1:]), _forward(turns[:-1]))
    step_walk = _angle_deg(_forward(walk[1:]), _forward(walk[:-1]))
    # from frame 8 on, every 8 frames, a turn of 60 to 200 degrees within 3 frames
    assert np.sum(step_turns > 20) >= 2 and step_turns.max() > 25
    assert step_walk.max() < 15
    np.testing.assert_allclose(_centers(turns), _centers(walk), atol=1e-9)  # same positions


@settings(max_examples=3, **_SETTINGS)
@given(seed=SEEDS, span=st.integers(8, 64))
def test_handheld_differs_from_its_smooth_path_by_small_nonzero_amounts(seed, span):
    scene = _scene(seed, "handheld")
    ext = np.stack([scene.pose(i, span) for i in range(40)])
    base = np.stack([scene.pose(i, span, base=True) for i in range(40)])
    moved = np.linalg.norm(_centers(ext) - _centers(base), axis=-1)
    turned = _angle_deg(_forward(ext), _forward(base))
    assert moved.min() > 1e-4 and 0.005 < moved.max() < 0.1
    assert turned.max() > 0.05 and turned.max() < 3
    assert np.max(np.abs(np.diff(moved))) < 0.03  # smooth: no jumps between frames
    traj = scene.trajectory  # the smooth base is the walk's path (scene coordinates)
    walk = dataclasses.replace(traj, kind="walk", jitter=None)
    np.testing.assert_allclose(traj.base_state(7, span)[0], walk.state(7, span)[0], atol=1e-12)


def test_orbit_circles_a_point_looking_at_it():
    scene = _scene(5, "orbit")
    ext = np.stack([scene.pose(i, 16) for i in range(16)])
    c = _centers(ext)
    mid = c.mean(axis=0)
    radius = np.linalg.norm((c - mid)[:, [0, 2]], axis=-1)
    assert radius.std() < 0.05 * radius.mean() and radius.mean() > 0.2
    angles = _angle_deg(_forward(ext), mid - c)
    assert angles.max() < 35  # looking towards the centre (with a downward pitch to the target)
    np.testing.assert_allclose(scene.pose(16, 16), ext[0], atol=1e-9)  # one turn per span


def test_unknown_kind_and_bad_arguments():
    with pytest.raises(ValueError, match="unknown trajectory"):
        ProceduralScene.from_seed(0, "spiral")
    with pytest.raises(ValueError, match="rooms >= 2"):
        ProceduralScene.from_seed(0, "revisit", rooms=1)
    with pytest.raises(ValueError, match="rooms must be"):
        ProceduralScene.from_seed(0, "walk", rooms=4)
    with pytest.raises(ValueError, match="multiples of 14"):
        procedural_scene(0, 2, (20, 28))
    with pytest.raises(ValueError, match="num_frames"):
        procedural_scene(0, 0)


# ----------------------------------------------------------------------------- streaming


@settings(max_examples=3, **_SETTINGS)
@given(seed=SEEDS, kind=KINDS, span=st.integers(3, 12))
def test_the_lazy_stream_equals_the_whole_sequence(seed, kind, span):
    whole = _scene(seed, kind).sequence(5, (14, 28), span=span)
    stream = procedural_frames(seed, (14, 28), kind, span=span)
    for i, (index, frame) in zip(range(5), stream):
        assert index == i
        for key in whole:
            np.testing.assert_array_equal(frame[key], whole[key][i])
    index, far = next(procedural_frames(seed, (14, 28), kind, span=span, start=3, stride=2))
    assert index == 3
    np.testing.assert_array_equal(far["images"], whole["images"][3])


def test_the_stream_holds_no_frames_as_it_goes():
    stream = procedural_frames(1, (14, 14), "revisit", span=40)
    for _ in range(10):
        next(stream)
    inner = stream.gi_yieldfrom  # ProceduralScene.frames, which renders each frame when drawn
    names = (sorted(stream.gi_frame.f_locals), sorted(inner.gi_frame.f_locals))
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for _ in range(190):
            next(stream)
        grown = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    assert (sorted(stream.gi_frame.f_locals), sorted(inner.gi_frame.f_locals)) == names
    for gen in (stream, inner):
        for value in gen.gi_frame.f_locals.values():
            assert not isinstance(value, (list, tuple, dict, set)) or len(value) <= 2
    # 190 frames of 14 x 14 hold 1.1 MB; what stays allocated is far less than one frame list
    assert grown < 200_000, grown


# ----------------------------------------------------------------------------- the fixed scene


def test_the_fixed_scene_is_as_it_was():
    """Values of ``synthetic_scene(4, (28, 42), seed=0)`` computed before the procedural scenes
    existed (tests/test_scene.py checks its invariants)."""
    out = synthetic_scene(4, (28, 42), seed=0)
    np.testing.assert_allclose(out["depth"].astype(np.float64).sum(), 33506.39125704765, rtol=1e-6)
    np.testing.assert_allclose(out["images"].astype(np.float64).mean(), 0.29358647880936356, rtol=1e-6)
    np.testing.assert_allclose(out["depth"][3, 5, 7], 8.508464, rtol=1e-6)
    np.testing.assert_allclose(
        out["images"][2, 20, 30], [0.3300827145576477, 0.2572330832481384, 0.24857808649539948], rtol=1e-6
    )
    np.testing.assert_allclose(out["points"][1, 10, 40], [4.0, -1.4143579006195068, 8.564377784729004], rtol=1e-6)
    np.testing.assert_allclose(
        out["extrinsic"][3],
        [
            [0.9800665974617004, 0.0, 0.19866932928562164, -1.0409953594207764],
            [0.0, 1.0, 0.0, 0.0],
            [-0.19866932928562164, 0.0, 0.9800665974617004, -0.6052508354187012],
        ],
        atol=1e-7,
    )
