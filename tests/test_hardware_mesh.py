"""Height maps as meshes (agpnet_taichi.hardware.mesh): watertight solids of exact volume, PLY/STL/GLB round
trips, terrain import by vertical ray casting, and bad input refused before anything is written."""

import numpy as np
import pytest
import rtree  # noqa: F401  (trimesh's ray engine, a test dependency)
import trimesh

from agpnet_taichi.hardware import mesh as hm
from agpnet_taichi.hardware.mesh import (
    default_base,
    export_height_map,
    height_map_to_mesh,
    mesh_to_height_map,
)

DX = 0.05


def piles(rng, shape=(24, 32), dx=DX) -> np.ndarray:
    """Gaussian piles on a flat site plus a little noise: a sim-like height map (m), zero over much of it."""
    rows, cols = shape
    y, x = np.meshgrid((np.arange(rows) + 0.5) * dx, (np.arange(cols) + 0.5) * dx, indexing="ij")
    h = np.zeros(shape)
    for _ in range(3):
        cx, cy = rng.uniform(0, cols * dx), rng.uniform(0, rows * dx)
        s = rng.uniform(0.1, 0.3)
        h += rng.uniform(0.1, 0.4) * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s * s))
    h += rng.normal(0, 0.01, shape)
    h[h < 0.02] = 0.0
    return h


def dyadic(rng, shape=(16, 20)) -> np.ndarray:
    """Heights on a 2^-12 m grid, so every vertex (corner means included) is exact in float32."""
    return np.round(rng.uniform(-0.2, 0.5, shape) * 4096) / 4096


def expected_volume(h, dx, base):
    return float((h - base).sum() * dx * dx)


def load(path):
    m = trimesh.load_mesh(path)
    if str(path).endswith(".glb"):
        m.apply_transform(np.linalg.inv(hm._Y_UP))
    return m


# ---- the solid ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("shape", [(1, 1), (1, 5), (4, 1), (24, 32)])
def test_solid_is_watertight_with_exact_volume(rng, shape):
    h = piles(rng, shape)
    h[-1, 0] = 0.0
    mesh = height_map_to_mesh(h, DX)
    base = default_base(h, DX)
    assert base == -DX                        # zeros in the map: one cell size below the lowest height
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.is_volume
    assert mesh.volume == pytest.approx(expected_volume(h, DX, base), rel=1e-9)
    assert mesh.bounds[0][2] == pytest.approx(base) and mesh.bounds[1][2] == pytest.approx(h.max())
    assert np.allclose(mesh.bounds[:, :2], [[0, 0], [shape[1] * DX, shape[0] * DX]])


def test_checkerboard_and_explicit_base_and_origin(rng):
    """A checkerboard (where a voxel-column solid would be non-manifold) and negative heights, with a base
    and an origin given: still a valid solid of the exact volume, sampled back exactly."""
    h = np.where(np.indices((9, 11)).sum(axis=0) % 2 == 0, 0.3, -0.1) + rng.normal(0, 1e-3, (9, 11))
    mesh = height_map_to_mesh(h, 0.1, base=-0.5, origin=(2.0, -1.0))
    assert mesh.is_watertight and mesh.is_volume
    assert mesh.volume == pytest.approx(expected_volume(h, 0.1, -0.5), rel=1e-9)
    assert np.allclose(mesh.bounds[:, :2], [[2.0, -1.0], [3.1, -0.1]])
    back = mesh_to_height_map(mesh, h.shape, 0.1, origin=(2.0, -1.0))
    assert np.max(np.abs(back - h)) < 1e-12


def test_default_base_is_zero_above_ground():
    h = np.full((3, 4), 0.2)
    h[1, 2] = 0.7
    assert default_base(h, DX) == 0.0
    mesh = height_map_to_mesh(h, DX)
    assert mesh.volume == pytest.approx(h.sum() * DX * DX, rel=1e-9)   # the simulator's total_volume
    assert default_base(h - 1.0, DX) == pytest.approx(-0.8 - DX)


# ---- round trips through files --------------------------------------------------------------------------------
@pytest.mark.parametrize("suffix", [".ply", ".stl", ".glb"])
def test_round_trip_through_file(tmp_path, rng, suffix):
    h = piles(rng)
    base = default_base(h, DX)
    path = export_height_map(tmp_path / f"site{suffix}", h, DX)
    assert path == tmp_path / f"site{suffix}" and path.stat().st_size > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]      # no temporary file left
    loaded = load(path)
    assert loaded.is_watertight and loaded.is_volume
    back = mesh_to_height_map(path, h.shape, DX)
    if suffix == ".ply":                      # double precision: exact
        assert np.max(np.abs(back - h)) < 1e-9
        assert loaded.volume == pytest.approx(expected_volume(h, DX, base), rel=1e-9)
    else:                                     # STL and glTF store float32
        assert np.max(np.abs(back - h)) < 1e-6
        assert loaded.volume == pytest.approx(expected_volume(h, DX, base), rel=1e-6)


@pytest.mark.parametrize("suffix", [".ply", ".stl", ".glb"])
def test_round_trip_exact_for_float32_values(tmp_path, rng, suffix):
    h = dyadic(rng)
    dx, base = 0.0625, -0.25
    path = export_height_map(tmp_path / f"site{suffix}", h, dx, base=base)
    loaded = load(path)
    assert loaded.is_watertight and loaded.is_volume
    assert loaded.volume == pytest.approx(expected_volume(h, dx, base), rel=1e-9)
    assert np.max(np.abs(mesh_to_height_map(path, h.shape, dx) - h)) < 1e-9


def test_glb_is_y_up(tmp_path, rng):
    h = piles(rng, (8, 12))
    path = export_height_map(tmp_path / "site.glb", h, DX, base=-0.1)
    raw = trimesh.load_mesh(path)                           # as a glTF viewer sees it: +Y up
    assert raw.bounds[0][1] == pytest.approx(-0.1) and raw.bounds[1][1] == pytest.approx(h.max(), abs=1e-6)
    assert np.allclose(raw.bounds[:, 2], [-8 * DX, 0.0])    # z = -y
    assert np.max(np.abs(mesh_to_height_map(raw, h.shape, DX, y_up=True) - h)) < 1e-6


# ---- meshes from elsewhere ---------------------------------------------------------------------------------
def test_box_on_a_ground_slab(tmp_path):
    ground = trimesh.creation.box(extents=(3.0, 2.0, 0.5))
    ground.apply_translation((1.5, 1.0, -0.25))             # top at z = 0 over x in [0, 3], y in [0, 2]
    block = trimesh.creation.box(extents=(0.43, 0.31, 0.2))
    block.apply_translation((1.0, 0.85, 0.1))               # x in [0.785, 1.215], y in [0.695, 1.005]
    scene = trimesh.util.concatenate([ground, block])
    shape, dx = (20, 30), 0.1
    y, x = np.meshgrid((np.arange(shape[0]) + 0.5) * dx, (np.arange(shape[1]) + 0.5) * dx, indexing="ij")
    expected = np.where((np.abs(x - 1.0) < 0.215) & (np.abs(y - 0.85) < 0.155), 0.2, 0.0)
    assert expected.sum() == pytest.approx(0.2 * 4 * 3)     # 4 columns x 3 rows of cells on the block
    assert np.max(np.abs(mesh_to_height_map(scene, shape, dx) - expected)) < 1e-12
    path = tmp_path / "terrain.stl"
    scene.export(path)
    assert np.max(np.abs(mesh_to_height_map(path, shape, dx) - expected)) < 1e-6


def test_tilted_plane_with_origin():
    a, b, c = 0.12, -0.07, 0.4
    corners = np.array([[-1.0, -1.0], [5.0, -1.0], [5.0, 4.0], [-1.0, 4.0]])
    vertices = np.column_stack([corners, a * corners[:, 0] + b * corners[:, 1] + c])
    plane = trimesh.Trimesh(vertices=vertices, faces=[[0, 1, 2], [0, 2, 3]])
    shape, dx, origin = (17, 23), 0.13, (0.3, 0.2)
    y, x = np.meshgrid(origin[1] + (np.arange(shape[0]) + 0.5) * dx, origin[0] + (np.arange(shape[1]) + 0.5) * dx,
                       indexing="ij")
    back = mesh_to_height_map(plane, shape, dx, origin=origin)
    assert np.max(np.abs(back - (a * x + b * y + c))) < 1e-12


def test_sphere_on_a_plane_takes_the_highest_hit():
    ground = trimesh.creation.box(extents=(2.0, 2.0, 0.1))
    ground.apply_translation((0.5, 0.5, -0.05))
    ball = trimesh.creation.icosphere(subdivisions=4, radius=0.3)
    ball.apply_translation((0.5, 0.5, 0.0))
    shape, dx = (20, 20), 0.05
    y, x = np.meshgrid((np.arange(20) + 0.5) * dx, (np.arange(20) + 0.5) * dx, indexing="ij")
    d2 = (x - 0.5) ** 2 + (y - 0.5) ** 2
    expected = np.sqrt(np.clip(0.09 - d2, 0, None))
    back = mesh_to_height_map(trimesh.util.concatenate([ground, ball]), shape, dx)
    inner = d2 < 0.25 ** 2
    assert np.max(np.abs(back[inner] - expected[inner])) < 0.005     # a faceted sphere: within its sagitta
    assert np.all(back[d2 > 0.31 ** 2] == 0.0)


def test_matches_trimesh_ray_engine(rng):
    mesh = height_map_to_mesh(piles(rng, (10, 12)), DX)
    shape, dx = (23, 29), 0.021                              # centres off the mesh's vertices
    y, x = np.meshgrid((np.arange(shape[0]) + 0.5) * dx, (np.arange(shape[1]) + 0.5) * dx, indexing="ij")
    origins = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, mesh.bounds[1][2] + 1.0)])
    loc, ray, _ = mesh.ray.intersects_location(origins, np.tile([0.0, 0.0, -1.0], (x.size, 1)))
    top = np.full(x.size, -np.inf)
    np.maximum.at(top, ray, loc[:, 2])
    assert np.allclose(mesh_to_height_map(mesh, shape, dx).ravel(), top, atol=1e-9)


def test_missed_cells_raise_or_fill():
    plane = trimesh.creation.box(extents=(1.0, 1.0, 0.2))
    plane.apply_translation((0.5, 0.5, 0.0))                 # covers x, y in [0, 1]; grid [0, 1.5] x [0, 1]
    with pytest.raises(ValueError, match=r"50 of 150 cell centres have no mesh below them.*fill="):
        mesh_to_height_map(plane, (10, 15), 0.1)
    h = mesh_to_height_map(plane, (10, 15), 0.1, fill=-1.0)
    assert np.all(h[:, :10] == pytest.approx(0.1)) and np.all(h[:, 10:] == -1.0)
    assert np.isnan(mesh_to_height_map(plane, (10, 15), 0.1, fill=np.nan)[:, 10:]).all()


# ---- bad input -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("heights, cell_size, match", [
    (np.array([[0.0, np.nan]]), DX, "heights must be finite: 1 of 2"),
    (np.array([[0.0, np.inf], [-np.inf, 1.0]]), DX, "heights must be finite: 2 of 4"),
    (np.zeros(5), DX, "heights must be a non-empty 2-D"),
    (np.zeros((2, 2, 2)), DX, "heights must be a non-empty 2-D"),
    (np.zeros((0, 3)), DX, "heights must be a non-empty 2-D"),
    ([["a", "b"]], DX, "heights must be"),
    (np.zeros((2, 2)), 0.0, "cell_size"),
    (np.zeros((2, 2)), -0.1, "cell_size"),
    (np.zeros((2, 2)), float("nan"), "cell_size"),
    (np.zeros((2, 2)), "0.1", "cell_size"),
    (np.zeros((2, 2)), True, "cell_size"),
])
@pytest.mark.parametrize("suffix", [".ply", ".glb"])
def test_bad_input_refused_before_writing(tmp_path, heights, cell_size, match, suffix):
    with pytest.raises(ValueError, match=match):
        height_map_to_mesh(heights, cell_size)
    with pytest.raises(ValueError, match=match):
        export_height_map(tmp_path / f"site{suffix}", heights, cell_size)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("kw, match", [
    ({"base": 0.0}, "base must be a finite number below the lowest height"),   # touches the lowest cell
    ({"base": 0.5}, "base must be"),
    ({"base": float("nan")}, "base must be"),
    ({"origin": (0.0,)}, "origin must be"),
    ({"origin": (0.0, float("inf"))}, "origin must be"),
])
def test_bad_base_or_origin(tmp_path, kw, match):
    with pytest.raises(ValueError, match=match):
        export_height_map(tmp_path / "site.stl", np.zeros((3, 3)), DX, **kw)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("name", ["site.obj", "site.ply.tmp", "site", "site.gltf"])
def test_bad_suffix_names_the_accepted_ones(tmp_path, name):
    with pytest.raises(ValueError, match=r"\.ply, \.stl, \.glb"):
        export_height_map(tmp_path / name, np.zeros((3, 3)), DX)
    assert list(tmp_path.iterdir()) == []


def test_suffix_is_case_insensitive(tmp_path):
    path = export_height_map(tmp_path / "SITE.STL", np.ones((3, 3)), DX)
    assert trimesh.load_mesh(path, file_type="stl").is_watertight


@pytest.mark.parametrize("suffix", [".ply", ".stl", ".glb"])
def test_failed_write_leaves_existing_file_and_no_temp(tmp_path, monkeypatch, suffix):
    path = tmp_path / f"site{suffix}"
    path.write_bytes(b"the old file")

    def boom(*args, **kwargs):
        raise OSError("disk full")

    if suffix == ".ply":
        monkeypatch.setattr(hm, "_ply_bytes", boom)
    else:
        monkeypatch.setattr(trimesh.Trimesh, "export", boom)
    with pytest.raises(OSError, match="disk full"):
        export_height_map(path, np.ones((4, 4)), DX)
    assert path.read_bytes() == b"the old file"
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


def test_failure_during_the_file_write_leaves_no_temp(tmp_path, monkeypatch):
    path = tmp_path / "site.ply"
    path.write_bytes(b"the old file")
    real_open = open

    class Failing:
        def __init__(self, fh):
            self.fh = fh

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

        def write(self, data):
            self.fh.write(data[: len(data) // 2])            # half written, then the disk fails
            raise OSError("disk full")

    monkeypatch.setattr(hm, "open", lambda p, mode="r": Failing(real_open(p, mode)), raising=False)
    with pytest.raises(OSError, match="disk full"):
        export_height_map(path, np.ones((4, 4)), DX)
    assert path.read_bytes() == b"the old file"
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


def test_import_bad_input(tmp_path):
    good = height_map_to_mesh(np.ones((3, 3)), DX)
    for shape in [(0, 3), (3,), (2.5, 3), "ab", (True, 3)]:
        with pytest.raises(ValueError, match="shape must be"):
            mesh_to_height_map(good, shape, DX)
    for cell_size in [0, -1.0, float("inf")]:
        with pytest.raises(ValueError, match="cell_size"):
            mesh_to_height_map(good, (3, 3), cell_size)
    with pytest.raises(ValueError, match="fill must be"):
        mesh_to_height_map(good, (3, 3), DX, fill="zero")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        mesh_to_height_map(tmp_path / "missing.ply", (3, 3), DX)
    (tmp_path / "junk.ply").write_bytes(b"not a ply at all")
    with pytest.raises(ValueError, match="could not be read"):
        mesh_to_height_map(tmp_path / "junk.ply", (3, 3), DX)
    with pytest.raises(ValueError, match="no triangles"):
        mesh_to_height_map(trimesh.Trimesh(), (3, 3), DX)
    with pytest.raises(TypeError, match="mesh_or_path must be"):
        mesh_to_height_map(np.ones((3, 3)), (3, 3), DX)


def test_config_grid_round_trip(tmp_path, rng):
    """A site's height map through a file and back onto the same SimConfig grid, as an initial state."""
    from agpnet_taichi import SimConfig

    config = SimConfig(shape=(12, 16), cell_size=0.05)
    h = np.round(piles(rng, config.shape, config.cell_size) / 1e-5) * 1e-5    # whole quanta, as the sim holds
    path = export_height_map(tmp_path / "site.ply", h, config.cell_size)
    back = mesh_to_height_map(path, config.shape, config.cell_size)
    assert np.max(np.abs(back - h)) < 1e-9
    assert np.array_equal(np.rint(back / config.quantum), np.rint(h / config.quantum))
