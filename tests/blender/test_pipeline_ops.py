# SPDX-License-Identifier: GPL-3.0-or-later
"""The pipeline operators on the tiny demo survey: values equal the core's, modal path, cancel,
poll and reports before the inputs exist, re-run idempotence, undo.

The tiny survey is generated once per session (shared with the other Blender test modules
through the session's base temporary folder), and the core's own run of it is made once
through ``core.cli.main`` (the console script's handler).
"""

from __future__ import annotations

import json
import os
import threading
from dataclasses import replace
from pathlib import Path

import bpy
import numpy as np
import pytest


# --------------------------------------------------------------------------------------------
# Session data (shared by the Blender test modules through the session's base temp folder)


def tiny_survey_path(tmp_path_factory) -> Path:
    """survey.toml of the tiny demo (seed 0), generated once per session."""
    from spectral_brdf.core.synthetic.config import SurveyConfig
    from spectral_brdf.core.synthetic.generate import generate_survey

    folder = tmp_path_factory.getbasetemp() / "demo-parent" / "tiny-seed0"
    if not (folder / "survey.toml").is_file():
        generate_survey(folder, SurveyConfig.preset("tiny", seed=0))
    return folder / "survey.toml"


def core_results_path(tmp_path_factory) -> Path:
    """The results folder of ``spectral-brdf run`` on the tiny survey (core.cli.main)."""
    from spectral_brdf.core.cli import main

    out = tmp_path_factory.getbasetemp() / "tiny-core-results"
    if not (out / "summary.json").is_file():
        assert main(["run", str(tiny_survey_path(tmp_path_factory)), "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="session")
def tiny_survey(tmp_path_factory) -> Path:
    return tiny_survey_path(tmp_path_factory)


@pytest.fixture(scope="session")
def core_segmentation(tiny_survey):
    from spectral_brdf.core.io.survey import load_survey
    from spectral_brdf.core.pipeline import segment_survey

    return segment_survey(load_survey(tiny_survey))


@pytest.fixture
def imported(addon, tiny_survey):
    """The tiny survey imported into the empty scene."""
    assert bpy.ops.spectral_brdf.import_survey(filepath=str(tiny_survey)) == {"FINISHED"}
    return bpy.context


def data_counts() -> dict:
    """How many of each datablock exist, and the nodes of every material (re-run checks)."""
    return {"objects": len(bpy.data.objects), "images": len(bpy.data.images),
            "materials": len(bpy.data.materials), "node_groups": len(bpy.data.node_groups),
            "meshes": len(bpy.data.meshes), "texts": len(bpy.data.texts),
            "nodes": sorted((m.name, len(m.node_tree.nodes)) for m in bpy.data.materials
                            if m.node_tree is not None),
            "image_names": sorted(i.name for i in bpy.data.images)}


def decode_labels(img, palette8: np.ndarray) -> np.ndarray:
    """A label image back to label ids: transparent -> 0, else the nearest palette colour."""
    from spectral_brdf.operators.mesh_data import image_pixels

    px = np.rint(image_pixels(img) * 255.0).astype(np.int64)
    d = ((px[:, :, None, :3] - palette8[None, None, 1:, :3].astype(np.int64)) ** 2).sum(axis=3)
    labels = d.argmin(axis=2) + 1
    labels[px[:, :, 3] < 128] = 0
    return labels


def gated(job):
    """Make a job stop at its first progress call until ``release`` is set (deterministic
    cancel tests). Returns (first_progress_seen, release)."""
    seen, release = threading.Event(), threading.Event()
    work = job.work

    def blocking(progress, cancel):
        def step(fraction, message):
            progress(fraction, message)
            seen.set()
            release.wait(30)

        return work(step, cancel)

    job.work = blocking
    return seen, release


def cancel_midway(context, job, finish) -> "Reports":
    """Drive a job modally, press Esc at its first progress call, and let it end.

    Asserts the driver ends CANCELLED; returns the reports.
    """
    from spectral_brdf.operators.jobs import ModalDriver

    reports = Reports()
    seen, release = gated(job)
    driver = ModalDriver(job, lambda ctx, res: (finish(ctx, res), {"FINISHED"})[1], reports)
    driver.start(context)
    assert seen.wait(30)
    assert driver.handle(context, "TIMER", "NOTHING") == {"RUNNING_MODAL"}
    assert driver.handle(context, "ESC", "PRESS") == {"RUNNING_MODAL"}
    release.set()
    assert job.wait(60)
    assert driver.handle(context, "TIMER", "NOTHING") == {"CANCELLED"}
    assert not driver.running  # timer removed, progress ended
    return reports


class Reports:
    """A stand-in for Operator.report: collects (type, message)."""

    def __init__(self):
        self.items = []

    def __call__(self, kinds, message):
        self.items.append((set(kinds), message))

    def of(self, kind):
        return [m for k, m in self.items if kind in k]


# --------------------------------------------------------------------------------------------
# Before the inputs exist


@pytest.mark.parametrize("op, message", [
    ("segment", "Import a survey"), ("compute_brdf", "Import a survey"),
    ("compute_normals", "point cloud"), ("propose_materials", "Import a survey"),
    ("pick_reference", "Import a survey"), ("open_report", "Measure the BRDFs first"),
    ("material_remove", "Select a material in the list first"),
    ("show_normal_colours", "Compute the normals first")])
def test_poll_explains_missing_inputs(addon, op, message):
    operator = getattr(bpy.ops.spectral_brdf, op)
    assert not operator.poll()
    with pytest.raises(RuntimeError, match=message):
        operator()


def test_survey_file_gone_is_one_line_error(addon, tmp_path):
    bpy.context.scene.spectral_brdf.survey_path = str(tmp_path / "gone.toml")
    with pytest.raises(RuntimeError) as err:
        bpy.ops.spectral_brdf.segment()
    text = str(err.value).strip()
    assert text == f"Error: {tmp_path / 'gone.toml'}: the survey file does not exist"
    assert "Traceback" not in text


# --------------------------------------------------------------------------------------------
# The scene's survey


def test_unedited_scene_runs_exactly_the_survey_file(imported, tiny_survey):
    from spectral_brdf.core.io.survey import load_survey
    from spectral_brdf.operators.pipeline_ops import scene_survey

    on_disk = load_survey(tiny_survey)
    ours = scene_survey(imported)
    assert ours.brdf == on_disk.brdf
    assert [m.threshold_rad for m in ours.materials] == [m.threshold_rad for m in on_disk.materials]
    assert [m.reference for m in ours.materials] == [m.reference for m in on_disk.materials]
    assert [m.name for m in ours.materials] == [m.name for m in on_disk.materials]


def test_the_sky_setting_comes_from_the_survey_and_goes_to_the_run(imported):
    from spectral_brdf.operators.pipeline_ops import scene_survey

    props = imported.scene.spectral_brdf
    assert props.sky == "NONE"                     # the demo survey says sky = "none"
    assert scene_survey(imported).radiometry.sky == "none"
    props.sky = "AUTO"
    assert scene_survey(imported).radiometry.sky == "auto"
    props.sky = "ESTIMATE"
    assert scene_survey(imported).radiometry.sky == "estimate"


def test_panel_mistakes_are_reported_not_raised(imported, tmp_path):
    props = imported.scene.spectral_brdf
    props.theta_i_edges_deg = "0, 40, 20"
    with pytest.raises(RuntimeError, match="Spectral BRDF settings: incident zenith edges "
                                           "'0, 40, 20' must increase strictly"):
        bpy.ops.spectral_brdf.compute_brdf(directory=str(tmp_path / "never"))
    assert not (tmp_path / "never").exists()
    props.theta_i_edges_deg = "0, 20, 40, 60, 80"
    props.materials[0].library_path = str(tmp_path / "missing.sli")
    with pytest.raises(RuntimeError, match="missing.sli: material 'red roof tile': the spectral "
                                           "library file does not exist"):
        bpy.ops.spectral_brdf.segment()
    assert bpy.data.images.get("SBRDF labels swath-1") is None


# --------------------------------------------------------------------------------------------
# segment


def test_segment_counts_and_label_maps_equal_core(imported, core_segmentation):
    from spectral_brdf.operators.pipeline_ops import (LABEL_MIX_NODE, LABEL_TEXTURE_NODE,
                                                      label_palette)

    assert bpy.ops.spectral_brdf.segment() == {"FINISHED"}
    props = imported.scene.spectral_brdf
    totals = sum(np.asarray(r.counts, dtype=np.int64) for r in core_segmentation.values())
    assert [m.samples_segmented for m in props.materials] == totals.tolist()
    assert totals.sum() > 200_000  # the tiny survey: 2 swaths of 200 x 640 px, mostly labelled
    palette8 = np.rint(label_palette(props) * 255).astype(np.int64)
    # The label colours are the survey's sRGB display colours (the list holds them linear).
    from spectral_brdf.core.io.survey import load_survey

    srgb = np.array([m.display_color for m in load_survey(props.survey_path).materials])
    np.testing.assert_array_equal(palette8[1:, :3], np.rint(srgb * 255))
    assert palette8[0, 3] == 0 and (palette8[1:, 3] == 255).all()
    for name, res in core_segmentation.items():
        img = bpy.data.images[f"SBRDF labels {name}"]
        assert tuple(img.size) == (res.labels.shape[1], res.labels.shape[0])
        assert img.packed_file is not None
        np.testing.assert_array_equal(decode_labels(img, palette8), res.labels)
        planes = [ob for ob in imported.scene.objects if ob.spectral_brdf.kind == "SWATH"
                  and ob.spectral_brdf.name_in_survey == name]
        assert len(planes) == 1
        nodes = planes[0].active_material.node_tree.nodes
        assert nodes[LABEL_TEXTURE_NODE].image == img
        out = planes[0].active_material.node_tree.get_output_node("ALL")
        assert out.inputs["Surface"].links[0].from_node == nodes[LABEL_MIX_NODE]


def test_segment_follows_edited_thresholds(imported, tiny_survey):
    from spectral_brdf.core.io.survey import load_survey
    from spectral_brdf.core.pipeline import segment_survey

    props = imported.scene.spectral_brdf
    props.materials[2].threshold_rad = 0.03  # grey pavement, 0.08 in the file
    assert bpy.ops.spectral_brdf.segment() == {"FINISHED"}
    survey = load_survey(tiny_survey)
    edited = replace(survey, materials=tuple(
        replace(m, threshold_rad=float(np.float32(0.03))) if i == 2 else m
        for i, m in enumerate(survey.materials)))
    expected = sum(np.asarray(r.counts) for r in segment_survey(edited).values())
    assert [m.samples_segmented for m in props.materials] == expected.tolist()
    unedited = sum(np.asarray(r.counts) for r in segment_survey(survey).values())
    assert expected[2] < unedited[2]


def test_segment_rerun_replaces_and_undo_restores(imported):
    bpy.ops.ed.undo_push(message="imported")
    assert bpy.ops.spectral_brdf.segment() == {"FINISHED"}
    bpy.ops.ed.undo_push(message="Segment Swaths")
    first = data_counts()
    counts = [m.samples_segmented for m in imported.scene.spectral_brdf.materials]
    assert bpy.ops.spectral_brdf.segment() == {"FINISHED"}
    assert data_counts() == first
    assert not any(".0" in n for n in first["image_names"])
    bpy.ops.ed.undo()
    props = bpy.context.scene.spectral_brdf
    assert [m.samples_segmented for m in props.materials] == [0] * len(counts)
    assert bpy.data.images.get("SBRDF labels swath-1") is None
    assert bpy.ops.spectral_brdf.segment() == {"FINISHED"}  # nothing stale after the undo
    assert [m.samples_segmented for m in bpy.context.scene.spectral_brdf.materials] == counts
    assert data_counts() == first


def test_segment_modal_driver_progress_and_finish(imported, core_segmentation):
    from spectral_brdf.operators.jobs import ModalDriver
    from spectral_brdf.operators.pipeline_ops import segment_job

    reports = Reports()
    job, finish = segment_job(imported)
    driver = ModalDriver(job, lambda ctx, res: (finish(ctx, res), {"FINISHED"})[1], reports)
    driver.start(imported)
    assert driver.handle(imported, "MOUSEMOVE", "NOTHING") == {"PASS_THROUGH"}
    assert job.wait(60)
    assert driver.handle(imported, "TIMER", "NOTHING") == {"FINISHED"}
    assert job.fraction == pytest.approx(1.0)
    totals = sum(np.asarray(r.counts) for r in core_segmentation.values())
    assert [m.samples_segmented for m in imported.scene.spectral_brdf.materials] == totals.tolist()
    assert reports.items == []


def test_segment_cancel_leaves_nothing(imported):
    from spectral_brdf.operators.pipeline_ops import segment_job

    before = data_counts()
    reports = cancel_midway(imported, *segment_job(imported))
    assert reports.of("WARNING") == ["Segmenting: cancelled, nothing was changed"]
    assert data_counts() == before
    assert all(m.samples_segmented == 0 for m in imported.scene.spectral_brdf.materials)


def test_a_running_job_refuses_a_second_start_and_unregister_stops_it(imported, addon):
    """Blender frees a running modal operator of an unregistered class without its cancel():
    unregister() itself must cancel the worker and remove the timer and the progress."""
    from spectral_brdf.core.pipeline import Cancelled
    from spectral_brdf.operators import jobs, pipeline_ops

    before = data_counts()
    job, finish = pipeline_ops.segment_job(imported)
    work = job.work

    def until_cancelled(progress, cancel):  # blocks at its first step until cancelled
        def step(fraction, message):
            progress(fraction, message)
            for _ in range(3000):
                if cancel():
                    break
                threading.Event().wait(0.01)

        return work(step, cancel)

    job.work = until_cancelled
    reports = Reports()
    driver = jobs.ModalDriver(job, finish, reports)
    jobs.begin_modal(imported, "segment", driver)
    assert driver.running and jobs.job_running("segment")
    assert not bpy.ops.spectral_brdf.segment.poll()
    with pytest.raises(RuntimeError, match="Segmentation is already running"):
        bpy.ops.spectral_brdf.segment()
    assert bpy.ops.spectral_brdf.compute_brdf.poll()  # another kind may run
    addon.unregister()
    try:
        assert job.done.is_set() and isinstance(job.error, Cancelled)
        assert not driver.running
        assert not jobs.modal_running("segment")
        assert not job._thread.is_alive()
    finally:
        addon.register()
    assert data_counts() == before and reports.items == []
    assert bpy.ops.spectral_brdf.segment.poll()


# --------------------------------------------------------------------------------------------
# compute_normals


def _cloud(context):
    return next(ob for ob in context.scene.objects if ob.spectral_brdf.kind == "POINT_CLOUD")


def test_normals_equal_core_on_the_demo_cloud(imported):
    from spectral_brdf.core.normals import estimate_normals
    from spectral_brdf.operators import mesh_data
    from spectral_brdf.operators.pipeline_ops import NORMAL_ATTRIBUTE, NORMAL_COLOUR_ATTRIBUTE

    ob = _cloud(imported)
    assert bpy.ops.spectral_brdf.compute_normals() == {"FINISHED"}
    got = mesh_data.get_point_attribute(ob.data, NORMAL_ATTRIBUTE)
    points = mesh_data.vertex_positions(ob.data).astype(np.float64)
    expected = estimate_normals(points, k=imported.scene.spectral_brdf.knn)
    assert got.shape == (len(ob.data.vertices), 3) == expected.shape
    np.testing.assert_allclose(got, expected, atol=2e-5)
    assert np.all(got[:, 2] >= 0)  # oriented up
    colour = mesh_data.get_point_attribute(ob.data, NORMAL_COLOUR_ATTRIBUTE)
    np.testing.assert_allclose(colour[:, :3], 0.5 * (expected + 1.0), atol=2e-5)
    first = data_counts()
    attrs = sorted(a.name for a in ob.data.attributes)
    assert bpy.ops.spectral_brdf.compute_normals(k=12) == {"FINISHED"}
    assert data_counts() == first and sorted(a.name for a in ob.data.attributes) == attrs
    np.testing.assert_allclose(mesh_data.get_point_attribute(ob.data, NORMAL_ATTRIBUTE),
                               estimate_normals(points, k=12), atol=2e-5)


def test_normal_colour_view_switches_the_point_material(imported):
    from spectral_brdf.operators.mesh_data import COLOUR_ATTRIBUTE
    from spectral_brdf.operators.pipeline_ops import NORMAL_COLOUR_ATTRIBUTE

    assert not bpy.ops.spectral_brdf.show_normal_colours.poll()  # no normals yet
    imported.scene.spectral_brdf.show_normals_colour = True
    assert bpy.ops.spectral_brdf.compute_normals() == {"FINISHED"}
    ob = _cloud(imported)

    def shown():
        names = set()
        for group in (m.node_group for m in ob.modifiers if m.type == "NODES"):
            for node in group.nodes:
                if node.bl_idname == "GeometryNodeSetMaterial":
                    mat = node.inputs["Material"].default_value
                    names |= {n.attribute_name for n in mat.node_tree.nodes
                              if n.bl_idname == "ShaderNodeAttribute"}
        return names, ob.data.color_attributes.active_color_name

    assert shown() == ({NORMAL_COLOUR_ATTRIBUTE}, NORMAL_COLOUR_ATTRIBUTE)
    assert bpy.ops.spectral_brdf.show_normal_colours(enable=False) == {"FINISHED"}
    assert shown() == ({COLOUR_ATTRIBUTE}, COLOUR_ATTRIBUTE)
    assert imported.scene.spectral_brdf.show_normals_colour is False
    # The panel's checkbox alone switches the view, both ways (its update callback).
    imported.scene.spectral_brdf.show_normals_colour = True
    assert shown() == ({NORMAL_COLOUR_ATTRIBUTE}, NORMAL_COLOUR_ATTRIBUTE)
    imported.scene.spectral_brdf.show_normals_colour = False
    assert shown() == ({COLOUR_ATTRIBUTE}, COLOUR_ATTRIBUTE)


def test_normals_on_the_real_autzen_cloud(addon, shared_data):
    from spectral_brdf.core.io.pointcloud import read_point_cloud
    from spectral_brdf.core.normals import estimate_normals
    from spectral_brdf.operators import mesh_data
    from spectral_brdf.operators.pipeline_ops import NORMAL_ATTRIBUTE

    path = shared_data / "autzen-lidar-rgb" / "autzen_trim.laz"
    assert bpy.ops.spectral_brdf.import_point_cloud(filepath=str(path)) == {"FINISHED"}
    ob = _cloud(bpy.context)
    assert bpy.ops.spectral_brdf.compute_normals(k=16) == {"FINISHED"}
    got = mesh_data.get_point_attribute(ob.data, NORMAL_ATTRIBUTE)
    assert got.shape == (110_000, 3)
    points = mesh_data.vertex_positions(ob.data).astype(np.float64)
    np.testing.assert_allclose(got, estimate_normals(points, k=16), atol=2e-5)
    # The same normals as from the file's float64 world coordinates (the float32 local
    # vertices lose nothing that matters).
    cloud = read_point_cloud(path)
    world = estimate_normals(cloud, k=16)
    cos = np.abs(np.einsum("ij,ij->i", got.astype(np.float64), world.astype(np.float64)))
    angle_deg = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    assert np.percentile(angle_deg, 99) < 0.5
    assert np.median(angle_deg) < 0.01


def test_normals_cancel_leaves_the_cloud_untouched(imported):
    from spectral_brdf.operators.pipeline_ops import NORMAL_ATTRIBUTE, normals_job

    ob = _cloud(imported)
    attrs = sorted(a.name for a in ob.data.attributes)
    reports = cancel_midway(imported, *normals_job(imported, chunk_points=20_000))
    assert sorted(a.name for a in ob.data.attributes) == attrs
    assert NORMAL_ATTRIBUTE not in ob.data.attributes
    assert reports.of("WARNING") == ["Normals: cancelled, nothing was changed"]


# --------------------------------------------------------------------------------------------
# compute_brdf


def test_compute_brdf_writes_the_core_results_and_loads_figures(imported, tmp_path,
                                                               tmp_path_factory):
    from PIL import Image

    from spectral_brdf.operators.mesh_data import image_pixels
    from spectral_brdf.operators.pipeline_ops import attach_results, result_image_names

    core = json.loads((core_results_path(tmp_path_factory) / "summary.json").read_text())
    out = tmp_path / "results"
    assert bpy.ops.spectral_brdf.compute_brdf(directory=str(out)) == {"FINISHED"}
    props = imported.scene.spectral_brdf
    assert props.results_dir == str(out)
    stored = json.loads(props.summary_json)
    assert stored == json.loads((out / "summary.json").read_text())
    for mine, ref in zip(stored["materials"], core["materials"], strict=True):
        for key in ("name", "samples_segmented", "samples_used", "discarded", "coverage_pct",
                    "normal_coverage_pct", "max_trimmed_variance_pct", "variability_ratio"):
            assert mine[key] == ref[key], (mine["name"], key)
    assert [m.samples_used for m in props.materials] == \
        [m["samples_used"] for m in core["materials"]]
    assert [m.samples_segmented for m in props.materials] == \
        [m["samples_segmented"] for m in core["materials"]]
    for entry in stored["materials"]:
        for key, filename in (("coverage", "coverage.png"), ("brdf_band", "brdf_band.png")):
            img = bpy.data.images[result_image_names(entry["slug"])[key]]
            with Image.open(out / "materials" / entry["slug"] / filename) as pic:
                png = np.asarray(pic.convert("RGB"))
            assert tuple(img.size) == (png.shape[1], png.shape[0])
            np.testing.assert_array_equal(np.rint(image_pixels(img)[..., :3] * 255), png)
    assert bpy.data.images.get("SBRDF labels swath-1") is not None  # labels from the results
    first = data_counts()
    attach_results(bpy.context, out, pack_images=False)  # what a re-run does after the run
    assert data_counts() == first
    assert len(first["image_names"]) == 2 * len(core["materials"]) + 4  # + labels, previews


def test_compute_brdf_cancel_writes_nothing_and_keeps_old_results(imported, tmp_path,
                                                                  tmp_path_factory):
    import shutil

    from spectral_brdf.operators.pipeline_ops import brdf_job

    out = tmp_path / "results"
    shutil.copytree(core_results_path(tmp_path_factory), out)
    old = (out / "summary.json").read_bytes()
    before = data_counts()
    job, finish, target = brdf_job(imported, str(out), overwrite=True)
    assert target == str(out)
    reports = cancel_midway(imported, job, finish)
    assert reports.of("WARNING") == ["Measuring BRDFs: cancelled, nothing was changed"]
    assert (out / "summary.json").read_bytes() == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results"]  # no partial sibling
    assert data_counts() == before
    assert imported.scene.spectral_brdf.results_dir == ""


def test_result_images_are_reused_and_never_take_the_users_image(imported, tmp_path_factory):
    from spectral_brdf.operators.pipeline_ops import attach_results, result_image_names

    out = core_results_path(tmp_path_factory)
    slug = json.loads((out / "summary.json").read_text())["materials"][0]["slug"]
    name = result_image_names(slug)["coverage"]
    mine = bpy.data.images.new(name, 4, 4)  # the user's own image that happens to have the name
    attach_results(imported, out, pack_images=True)
    assert mine.name == name + " (not Spectral BRDF)" and mine.source == "GENERATED"
    img = bpy.data.images[name]
    assert img.source == "FILE" and img.packed_file is not None
    assert os.path.samefile(bpy.path.abspath(img.filepath),
                            out / "materials" / slug / "coverage.png")
    first = data_counts()
    attach_results(imported, out, pack_images=False)  # a re-run, linked this time
    assert data_counts() == first and bpy.data.images[name] == img
    assert img.packed_file is None
    from PIL import Image

    with Image.open(out / "materials" / slug / "coverage.png") as png:
        assert tuple(img.size) == png.size  # the figure, reloaded from the file


def test_default_results_folder(addon, tmp_path):
    import tempfile

    from spectral_brdf.operators.pipeline_ops import default_results_dir

    assert default_results_dir("synthetic campus") == os.path.join(
        tempfile.gettempdir(), "spectral_brdf_results", "synthetic-campus")
    blend = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    assert default_results_dir("x") == str(tmp_path / "spectral_brdf_results")


def test_results_of_another_layout_are_reported(imported, tmp_path):
    from spectral_brdf.operators.jobs import ModalDriver
    from spectral_brdf.operators.pipeline_ops import brdf_job

    # A finished job whose folder is not a results folder: the finish reports, builds nothing.
    reports = Reports()
    job, finish, _ = brdf_job(imported, str(tmp_path / "res"))
    job.work = lambda progress, cancel: {}
    driver = ModalDriver(job, lambda ctx, res: (finish(ctx, res), {"FINISHED"})[1], reports)
    driver.start(imported)
    assert job.wait(10)
    assert driver.handle(imported, "TIMER", "NOTHING") == {"CANCELLED"}
    assert reports.of("ERROR") == [
        f"{tmp_path / 'res'}: is not a folder (expected a results folder)"]


# --------------------------------------------------------------------------------------------
# propose_materials, open_report, load_demo


def test_propose_materials_adds_the_core_candidates(imported, tiny_survey):
    from spectral_brdf.core.io.cube import open_cube
    from spectral_brdf.core.io.survey import load_survey
    from spectral_brdf.core.bands import swath_bands
    from spectral_brdf.core.sam import propose_materials

    props = imported.scene.spectral_brdf
    assert bpy.ops.spectral_brdf.propose_materials(swath="swath-2", count=4,
                                                   replace_list=True) == {"FINISHED"}
    survey = load_survey(tiny_survey)
    swath = survey.swath("swath-2")
    with open_cube(swath.path) as cube:
        band_idx, _, _ = swath_bands(survey, swath, cube)
        found = propose_materials(cube, bands=band_idx, n_max=4, angle_rad=0.1, seed=0)
    assert len(props.materials) == len(found) >= 2
    for item, cand in zip(props.materials, found):
        assert (item.reference_kind, item.swath, item.row, item.col) == \
            ("SWATH", "swath-2", cand.row, cand.col)
        assert item.threshold_rad == pytest.approx(1.5 * cand.p95_angle_rad, rel=1e-6)
    assert bpy.ops.spectral_brdf.segment() == {"FINISHED"}
    assert sum(m.samples_segmented for m in props.materials) > 0


def test_open_report_loads_the_text(imported, tmp_path_factory):
    from spectral_brdf.operators.pipeline_ops import REPORT_TEXT, attach_results

    out = core_results_path(tmp_path_factory)
    attach_results(imported, out)
    for _ in range(2):
        assert bpy.ops.spectral_brdf.open_report() == {"FINISHED"}
    assert len(bpy.data.texts) == 1
    assert bpy.data.texts[REPORT_TEXT].as_string() == (out / "report.md").read_text()


def test_load_demo_reuses_a_current_survey_and_imports_it(addon, tiny_survey):
    parent = tiny_survey.parent.parent  # .../demo-parent/tiny-seed0/survey.toml
    stamp = tiny_survey.stat().st_mtime_ns
    assert bpy.ops.spectral_brdf.load_demo(size="tiny", directory=str(parent)) == {"FINISHED"}
    assert tiny_survey.stat().st_mtime_ns == stamp  # reused, not written again
    props = bpy.context.scene.spectral_brdf
    assert Path(props.survey_path) == tiny_survey
    assert len(props.materials) == 8
    kinds = sorted(ob.spectral_brdf.kind for ob in bpy.context.scene.objects)
    assert kinds.count("SWATH") == 2 and kinds.count("POINT_CLOUD") == 1
    first = data_counts()
    assert bpy.ops.spectral_brdf.load_demo(size="tiny", directory=str(parent)) == {"FINISHED"}
    assert data_counts() == first


def test_demo_generation_cancel_leaves_no_folder(addon, tmp_path):
    from spectral_brdf.core.pipeline import Cancelled
    from spectral_brdf.core.synthetic.config import SurveyConfig
    from spectral_brdf.operators.demo import demo_folder, demo_is_current, generate_atomically

    folder = demo_folder("tiny", 3, True, str(tmp_path))
    assert folder == str(tmp_path / "tiny-seed3")
    config = SurveyConfig.preset("tiny", seed=3)
    calls = []
    with pytest.raises(Cancelled):
        generate_atomically(folder, config, lambda f, m: calls.append(m), lambda: len(calls) >= 2)
    assert len(calls) == 2
    assert list(tmp_path.iterdir()) == []
    assert not demo_is_current(folder, config)
