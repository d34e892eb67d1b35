"""Outlier removal against PCL's documented result and Open3D, point for point; the clean CLI."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import need_data

from aerotwin.core.outliers import (mean_neighbour_distance, statistical_outlier_mask,
                                         threshold_outlier_mask)
from aerotwin.processor.tools import clean_main, read_xyz


def _bun0() -> np.ndarray:
    return read_xyz(need_data("c_library_documented_scans", "bun0.pcd"))


def test_statistical_matches_pcl_documented_result_on_bun0():
    pts = _bun0()
    kept = statistical_outlier_mask(pts, mean_k=50, std_ratio=1.0)
    # PCL test/filters/test_filters.cpp, TEST (StatisticalOutlierRemoval, Filters)
    assert kept.sum() == 352 and (~kept).sum() == 45
    np.testing.assert_allclose(pts[kept][-1], [-0.034667, 0.15131, -0.00071029], atol=1e-4)
    np.testing.assert_allclose(pts[~kept][-1], [-0.07793, 0.17516, -0.0444], atol=1e-4)


@pytest.mark.parametrize("k,ratio", [(50, 1.0), (20, 0.5), (8, 2.0)])
def test_statistical_matches_open3d_point_for_point(k, ratio):
    import open3d as o3d

    pts = _bun0()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    _, ind = pc.remove_statistical_outlier(nb_neighbors=k, std_ratio=ratio)
    np.testing.assert_array_equal(np.flatnonzero(statistical_outlier_mask(pts, k, ratio, convention="open3d")), ind)


def test_threshold_mode_equals_brute_force():
    rng = np.random.default_rng(0)
    pts = np.vstack([rng.normal(0, 1, (300, 3)), rng.uniform(-20, 20, (20, 3))])
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    brute = np.sort(d, axis=1)[:, 1:9].mean(axis=1)  # 8 nearest, the point itself excluded
    np.testing.assert_allclose(mean_neighbour_distance(pts, 8), brute, rtol=1e-12)
    np.testing.assert_array_equal(threshold_outlier_mask(pts, 8, 0.6), brute <= 0.6)


def test_clean_cli_on_pcd_ply_and_laz(tmp_path, capsys):
    src = need_data("c_library_documented_scans", "bun0.pcd")
    assert clean_main([str(src), str(tmp_path / "b.ply")]) == 0
    assert "kept 352 points, removed 45" in capsys.readouterr().out
    assert len(read_xyz(tmp_path / "b.ply")) == 352
    assert clean_main([str(src), str(tmp_path / "b.laz"), "--threshold", "0.01", "--neighbours", "8"]) == 0
    out = capsys.readouterr().out
    expected = int(threshold_outlier_mask(read_xyz(src), 8, 0.01).sum())
    assert f"kept {expected} points" in out
    las_pts = read_xyz(tmp_path / "b.laz")
    assert len(las_pts) == expected
    assert clean_main([str(tmp_path / "b.laz"), str(tmp_path / "c.las"), "--mean-k", "10", "--std-ratio", "1"]) == 0
    assert len(read_xyz(tmp_path / "c.las")) == int(statistical_outlier_mask(las_pts, 10, 1.0).sum())
    assert clean_main([str(src), str(tmp_path / "x.xyz")]) == 1
