# SPDX-License-Identifier: GPL-3.0-or-later
"""Whole runs on the tiny demo with the input faults of issue 11 that only the pipeline sees:
a far outlier point in the cloud, a sensor below the surface it looks at."""

from __future__ import annotations

import numpy as np
import pytest

from spectral_brdf.core import pipeline
from spectral_brdf.core.errors import InputError
from spectral_brdf.core.io.pointcloud import PointCloud, read_point_cloud, write_las
from survey_edit import edited_survey


def test_a_far_outlier_point_does_not_size_the_dsm(tiny, tiny_run, tmp_path):
    cloud = read_point_cloud(tiny / "cloud.laz")
    far = cloud.xyz[:1] + np.array([10_000.0, 10_000.0, 0.0])   # 14 km away: 37 GiB of DSM
    path = write_las(tmp_path / "outlier.laz", PointCloud(
        xyz=np.vstack([cloud.xyz, far]), origin=cloud.origin,
        rgb=None if cloud.rgb is None else np.vstack([cloud.rgb, cloud.rgb[:1]]),
        classification=None, normals=None, path=None))

    def edit(doc):
        doc["point_cloud"]["path"] = str(path)

    summary = pipeline.run_survey(edited_survey(tiny, tmp_path / "s", edit), tmp_path / "out")
    assert summary["point_cloud"]["points_outside_dsm"] == 1
    assert summary["point_cloud"]["points"] == cloud.count + 1
    assert summary["point_cloud"]["dsm_cell_m"] == tiny_run["summary"]["point_cloud"]["dsm_cell_m"]
    used = [m["samples_used"] for m in summary["materials"]]
    want = [m["samples_used"] for m in tiny_run["summary"]["materials"]]
    # the same raster; the noise floor and spacing probes see one more point (every n-th
    # point of the index order), so a few samples near the thresholds change
    np.testing.assert_allclose(used, want, rtol=0.01)


@pytest.mark.parametrize("altitude_m", [0.0, 455.0])
def test_a_sensor_below_the_surface_is_refused(tiny, tmp_path, altitude_m):
    # the demo's ground is at 450 m: 0 is "a height above ground given as 0", 455 m is below
    # its roofs (a flight line given above ground)
    def edit(doc):
        for flight in doc["flight"]:
            for swath in flight["swath"]:
                swath["sensor"]["altitude_m"] = altitude_m

    with pytest.raises(InputError, match="is not above the surface"):
        pipeline.run_survey(edited_survey(tiny, tmp_path / "s", edit), tmp_path / "out")
    assert not (tmp_path / "out").exists()
