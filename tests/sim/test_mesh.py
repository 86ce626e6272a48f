"""Mesh loading and cleaning: YCB names and files, bad inputs, components,
duplicate vertices; the surface-aligned voxelization."""

import numpy as np
import pytest
import trimesh
from scipy import ndimage

from matisse_jax.sim.voxelize import clean_mesh, load_mesh, voxelize


def _write(path, text):
  path.write_text(text)
  return str(path)


def test_loads_a_ycb_object_by_name():
  mesh = load_mesh("006_mustard_bottle")
  assert isinstance(mesh, trimesh.Trimesh) and len(mesh.faces) > 1000
  assert len(mesh.split(only_watertight=False)) == 1
  assert 0.1 < mesh.extents.max() < 0.3  # metres


@pytest.mark.parametrize("suffix", ["stl", "obj", "ply", "glb"])
def test_loads_any_trimesh_format_by_path(tmp_path, suffix):
  box = trimesh.creation.box(extents=(0.1, 0.2, 0.3))
  path = tmp_path / f"box.{suffix}"
  box.export(str(path))
  mesh = load_mesh(path)  # os.PathLike works too
  np.testing.assert_allclose(mesh.extents, [0.1, 0.2, 0.3], atol=1e-6)
  assert len(mesh.vertices) == 8


def test_keeps_the_largest_component_and_merges_duplicates(tmp_path):
  big = trimesh.creation.box(extents=(0.2, 0.2, 0.2))
  small = trimesh.creation.box(extents=(0.01, 0.01, 0.01),
                               transform=trimesh.transformations.translation_matrix((1, 0, 0)))
  soup = trimesh.util.concatenate([big, small])
  # A triangle soup: every face with its own three vertices.
  soup = trimesh.Trimesh(vertices=soup.triangles.reshape(-1, 3),
                         faces=np.arange(3 * len(soup.faces)).reshape(-1, 3), process=False)
  path = tmp_path / "two.ply"
  soup.export(str(path))
  mesh = load_mesh(str(path))
  assert len(mesh.faces) == 12 and len(mesh.vertices) == 8
  np.testing.assert_allclose(mesh.extents, [0.2, 0.2, 0.2], atol=1e-6)


def test_rejects_missing_files_and_unknown_names(tmp_path):
  with pytest.raises(ValueError, match="no mesh file or YCB object"):
    load_mesh(str(tmp_path / "missing.stl"))
  with pytest.raises(ValueError, match="no mesh file or YCB object"):
    load_mesh("999_not_an_object")
  with pytest.raises(ValueError, match="name_or_path"):
    load_mesh("")
  with pytest.raises(ValueError, match="name_or_path"):
    load_mesh(42)


def test_rejects_unreadable_and_empty_files(tmp_path):
  garbage = tmp_path / "garbage.stl"
  garbage.write_bytes(b"\x00\x01not a mesh" * 8)
  with pytest.raises(ValueError, match="no faces|cannot read"):
    load_mesh(str(garbage))
  with pytest.raises(ValueError, match="no faces"):
    load_mesh(_write(tmp_path / "empty.obj", "# nothing here\n"))
  with pytest.raises(ValueError, match="no faces"):
    load_mesh(_write(tmp_path / "points.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n"))


def test_rejects_non_finite_vertices(tmp_path):
  path = _write(tmp_path / "nan.obj", "v 0 0 0\nv nan 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\n")
  with pytest.raises(ValueError, match="non-finite"):
    load_mesh(path)


def test_rejects_degenerate_meshes(tmp_path):
  with pytest.raises(ValueError, match="degenerate"):
    load_mesh(_write(tmp_path / "line.obj", "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n"))
  with pytest.raises(ValueError, match="flat"):
    load_mesh(_write(tmp_path / "flat.obj",
                     "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3\n"))
  with pytest.raises(ValueError, match="not a triangle mesh"):
    clean_mesh("not a mesh")


def test_clean_mesh_does_not_modify_its_input():
  box = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
  soup = trimesh.Trimesh(vertices=box.triangles.reshape(-1, 3),
                         faces=np.arange(36).reshape(-1, 3), process=False)
  cleaned = clean_mesh(soup)
  assert len(soup.vertices) == 36 and len(cleaned.vertices) == 8


def test_surface_voxelization_marks_the_cells_the_surface_passes_through():
  sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
  obj = voxelize(sphere, grid_size=16, token_grid=4, method="surface")
  pitch = obj.edge / 16
  origin = np.asarray(obj.center) - obj.edge / 2
  centers = origin + (np.argwhere(np.ones((16,) * 3)) + 0.5) * pitch
  radius = np.linalg.norm(centers, axis=1).reshape(16, 16, 16)
  # Cells wholly inside the sphere are filled, cells wholly outside empty.
  half_diagonal = np.sqrt(3) / 2 * pitch
  assert obj.occupancy[radius < 0.1 - half_diagonal].all()
  assert not obj.occupancy[radius > 0.1 + half_diagonal].any()
  surface = obj.occupancy & ~ndimage.binary_erosion(obj.occupancy)
  assert np.all(np.abs(radius[surface] - 0.1) <= half_diagonal + 1e-3)
  with pytest.raises(ValueError, match="method"):
    voxelize(sphere, method="magic")


def test_voxelize_accepts_a_center():
  box = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
  box.apply_translation((0, 0, 0.05))  # resting on z = 0
  edge = 0.1 * 1.05
  obj = voxelize(box, grid_size=16, token_grid=4, center=(0, 0, edge / 2), method="surface")
  assert obj.occupancy[:, :, 0].any()  # the cube's bottom face is the support plane
  np.testing.assert_allclose(obj.center, [0, 0, edge / 2], atol=1e-7)
