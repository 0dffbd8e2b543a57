import numpy as np
import pytest
from plyfile import PlyData, PlyElement

from hi2gsloc_ros.map.gaussians import (
    SH_C0,
    GaussianCloud,
    GaussianFormatError,
    ply_property_names,
    read_ply,
    rgb_to_sh_dc,
    write_ply,
)


def random_cloud(n=7, degree=1, dim=None, seed=0, feature_dtype=np.float32):
    rng = np.random.default_rng(seed)
    k = (degree + 1) ** 2
    return GaussianCloud(
        means=rng.normal(size=(n, 3)),
        quats=rng.normal(size=(n, 4)),
        log_scales=rng.normal(size=(n, 3)) - 3,
        opacity_logits=rng.normal(size=n),
        sh=rng.normal(size=(n, k, 3)),
        features=None if dim is None else rng.normal(size=(n, dim)).astype(feature_dtype),
    )


def assert_clouds_equal(a, b):
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    if a.features is None:
        assert b.features is None
    else:
        np.testing.assert_array_equal(a.features.astype(np.float32), b.features)


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
@pytest.mark.parametrize("dim", [None, 5])
def test_roundtrip(tmp_path, degree, dim):
    cloud = random_cloud(degree=degree, dim=dim, seed=degree)
    path = write_ply(tmp_path / "c.ply", cloud)
    back = read_ply(path)
    assert back.sh_degree == degree
    assert back.feature_dim == (dim or 0)
    assert_clouds_equal(cloud, back)
    assert list(tmp_path.iterdir()) == [path]  # no temp file left behind


def test_file_layout_is_what_a_3dgs_viewer_expects(tmp_path):
    cloud = random_cloud(n=4, degree=3, dim=3)
    path = write_ply(tmp_path / "c.ply", cloud)
    ply = PlyData.read(str(path))
    assert not ply.text and ply.byte_order == "<"
    assert [el.name for el in ply.elements] == ["vertex"]
    props = ply["vertex"].properties
    names = [p.name for p in props]
    expected = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    expected += [f"f_rest_{i}" for i in range(45)]
    expected += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    expected += ["loc_0", "loc_1", "loc_2"]
    assert names == expected == ply_property_names(3, 3)
    assert all(p.val_dtype == "f4" for p in props)
    v = ply["vertex"].data
    np.testing.assert_array_equal(v["nx"], 0.0)
    np.testing.assert_array_equal(v["opacity"], cloud.opacity_logits)
    np.testing.assert_array_equal(v["rot_0"], cloud.quats[:, 0])  # w first
    # Channel-major f_rest: coefficient k (1-based) of channel c is f_rest_{c*15 + k-1}.
    np.testing.assert_array_equal(v["f_rest_0"], cloud.sh[:, 1, 0])
    np.testing.assert_array_equal(v["f_rest_14"], cloud.sh[:, 15, 0])
    np.testing.assert_array_equal(v["f_rest_15"], cloud.sh[:, 1, 1])
    np.testing.assert_array_equal(v["f_rest_44"], cloud.sh[:, 15, 2])
    header = path.read_bytes().split(b"end_header\n")[0].decode()
    assert "format binary_little_endian 1.0" in header and "property float f_rest_44" in header


def test_reads_hand_built_inria_file_with_semantic_features(tmp_path):
    # A file as Inria's / Feature-3DGS's code writes it, built column by column with plyfile (degree 1: 9 f_rest).
    n = 3
    names = ply_property_names(1, 2, "semantic_")
    arr = np.zeros(n, dtype=[(name, "f4") for name in names])
    for j, name in enumerate(names):
        arr[name] = np.arange(n) * 100 + j
    path = tmp_path / "inria.ply"
    PlyData([PlyElement.describe(arr, "vertex")]).write(str(path))
    cloud = read_ply(path)
    assert cloud.sh_degree == 1 and cloud.feature_dim == 2
    col = {name: j for j, name in enumerate(names)}
    i = 2
    np.testing.assert_array_equal(cloud.means[i], [200 + col["x"], 200 + col["y"], 200 + col["z"]])
    np.testing.assert_array_equal(cloud.sh[i, 0], [200 + col[f"f_dc_{c}"] for c in range(3)])
    # sh[:, k, c] = f_rest_{c*3 + k-1}
    for k in range(1, 4):
        for c in range(3):
            assert cloud.sh[i, k, c] == 200 + col[f"f_rest_{c * 3 + k - 1}"]
    np.testing.assert_array_equal(cloud.quats[i], [200 + col[f"rot_{j}"] for j in range(4)])
    np.testing.assert_array_equal(cloud.features[i], [200 + col["semantic_0"], 200 + col["semantic_1"]])


def test_reads_file_without_normals(tmp_path):
    names = [nm for nm in ply_property_names(0) if nm not in ("nx", "ny", "nz")]
    arr = np.ones(2, dtype=[(nm, "f4") for nm in names])
    PlyData([PlyElement.describe(arr, "vertex")]).write(str(tmp_path / "a.ply"))
    assert len(read_ply(tmp_path / "a.ply")) == 2


def _write_props(path, names, values=None):
    arr = np.ones(2, dtype=[(nm, "f4") for nm in names])
    if values:
        for k, v in values.items():
            arr[k] = v
    PlyData([PlyElement.describe(arr, "vertex")]).write(str(path))


def test_missing_property(tmp_path):
    _write_props(tmp_path / "bad.ply", [nm for nm in ply_property_names(0) if nm != "scale_1"])
    with pytest.raises(GaussianFormatError, match=r"bad\.ply: missing vertex property 'scale_1'"):
        read_ply(tmp_path / "bad.ply")


def test_impossible_f_rest_count(tmp_path):
    names = ply_property_names(0) + [f"f_rest_{i}" for i in range(6)]
    _write_props(tmp_path / "bad.ply", names)
    with pytest.raises(GaussianFormatError, match=r"bad\.ply: 6 f_rest_\* properties match no SH degree"):
        read_ply(tmp_path / "bad.ply")


def test_non_finite_value(tmp_path):
    _write_props(tmp_path / "nan.ply", ply_property_names(0), {"opacity": [0.0, np.nan]})
    with pytest.raises(GaussianFormatError, match=r"nan\.ply: property 'opacity' has a non-finite value at vertex 1"):
        read_ply(tmp_path / "nan.ply")


def test_unreadable_and_missing_files(tmp_path):
    (tmp_path / "junk.ply").write_bytes(b"not a ply at all")
    with pytest.raises(GaussianFormatError, match=r"junk\.ply: not a readable PLY file"):
        read_ply(tmp_path / "junk.ply")
    with pytest.raises(GaussianFormatError, match=r"nope\.ply: no such PLY file"):
        read_ply(tmp_path / "nope.ply")


def test_writer_refuses_non_finite_and_keeps_old_file(tmp_path):
    good = random_cloud()
    path = write_ply(tmp_path / "c.ply", good)
    bad = random_cloud()
    bad.log_scales[3, 1] = np.inf
    with pytest.raises(GaussianFormatError, match=r"non-finite values in property 'scale_1'"):
        write_ply(path, bad)
    assert_clouds_equal(good, read_ply(path))
    assert list(tmp_path.iterdir()) == [path]


def test_shape_validation():
    with pytest.raises(GaussianFormatError, match=r"quats must have shape \[3, 4\]"):
        GaussianCloud(np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3), np.zeros((3, 1, 3)))
    with pytest.raises(GaussianFormatError, match=r"sh must have shape .* K in \(1, 4, 9, 16\), got \(3, 2, 3\)"):
        GaussianCloud(np.zeros((3, 3)), np.zeros((3, 4)), np.zeros((3, 3)), np.zeros(3), np.zeros((3, 2, 3)))
    with pytest.raises(GaussianFormatError, match=r"features must have shape \[N=3, D\]"):
        GaussianCloud(np.zeros((3, 3)), np.zeros((3, 4)), np.zeros((3, 3)), np.zeros(3), np.zeros((3, 1, 3)),
                      features=np.zeros((2, 4)))


def test_activations_and_helpers():
    c = random_cloud(n=5, degree=2, dim=4, feature_dtype=np.float16)
    assert c.features.dtype == np.float16
    np.testing.assert_allclose(c.scales(), np.exp(c.log_scales), rtol=1e-6)
    np.testing.assert_allclose(c.opacities(), 1 / (1 + np.exp(-c.opacity_logits)), rtol=1e-6)
    np.testing.assert_allclose(c.colors(), np.clip(0.5 + SH_C0 * c.sh[:, 0], 0, 1), rtol=1e-6)
    rgb = np.array([[0.1, 0.5, 0.9]])
    np.testing.assert_allclose(0.5 + SH_C0 * rgb_to_sh_dc(rgb), rgb, atol=1e-6)
    assert c.nbytes == 5 * (3 + 4 + 3 + 1 + 27) * 4 + 5 * 4 * 2
    sub = c.subset(np.array([4, 0]))
    np.testing.assert_array_equal(sub.means, c.means[[4, 0]])
    assert len(c.subset(c.opacity_logits > 0)) == int((c.opacity_logits > 0).sum())
    both = GaussianCloud.concat([c, sub])
    assert len(both) == 7 and both.sh_degree == 2
    np.testing.assert_array_equal(both.features[5:], sub.features)
    empty = GaussianCloud.empty(sh_degree=2, feature_dim=4)
    assert len(empty) == 0 and len(GaussianCloud.concat([empty, c])) == 5


def test_concat_mismatch():
    with pytest.raises(GaussianFormatError, match=r"cloud 1 has SH degree 0, cloud 0 has 1"):
        GaussianCloud.concat([random_cloud(degree=1), random_cloud(degree=0)])
    with pytest.raises(GaussianFormatError, match=r"cloud 1 has feature_dim 0, cloud 0 has 3"):
        GaussianCloud.concat([random_cloud(dim=3), random_cloud()])
    with pytest.raises(GaussianFormatError, match=r"at least one cloud"):
        GaussianCloud.concat([])
