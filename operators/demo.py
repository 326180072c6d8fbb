# SPDX-License-Identifier: GPL-3.0-or-later
"""Operators: write the synthetic ground-truth demo survey into a folder, or load it.

Both write the survey atomically (a hidden sibling folder renamed at the end) and, from the UI,
in the background with a progress bar and Esc to cancel (the *paper* size takes minutes).
"""

from __future__ import annotations

import os

import bpy

from ..core.folders import check_demo_target  # shared with the CLI demo
from ..core.folders import demo_generator as _demo_generator
from .jobs import Job, JobOperator
from .pipeline_ops import import_survey

_TINY = ("tiny", "Tiny", "A few seconds; the size the tests use")
_DEMO = ("demo", "Demo", "The default demo survey")
_PAPER = ("paper", "Paper", "Table 1 scale of Jurado et al. 2021 (slow, gigabytes)")


def _size_property(items, default: str):
    return bpy.props.EnumProperty(name="Size", items=items, default=default)


def _seed_property():
    return bpy.props.IntProperty(name="Seed", default=0, min=0, description="Random seed")


def _noise_property():
    return bpy.props.BoolProperty(name="Noise", default=True,
                                  description="Simulate sensor and point-cloud noise")


class SPECTRAL_BRDF_OT_generate_demo(JobOperator, bpy.types.Operator):
    """Write the synthetic ground-truth survey (point cloud, hyperspectral swaths, survey.toml)"""

    bl_idname = "spectral_brdf.generate_demo"
    bl_label = "Generate Demo Survey"
    bl_options = {"REGISTER"}  # writes files, no Blender data
    job_kind = "generate_demo"
    busy_message = "A demo survey is already being written"

    directory: bpy.props.StringProperty(
        name="Folder", subtype="DIR_PATH",
        description="Folder to write the demo survey into (created if missing; an existing one "
                    "must be empty or hold an earlier demo survey)")
    size: _size_property((_TINY, _DEMO, _PAPER), "demo")
    seed: _seed_property()
    noise: _noise_property()

    @classmethod
    def poll(cls, context):
        return cls.poll_idle()

    def invoke(self, context, event):
        # After the file browser Blender calls execute(); from the UI that runs in the
        # background like the other long steps.
        self._from_browser = True
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        if getattr(self, "_from_browser", False) and context.window is not None:
            return self.start_modal(context)
        return super().execute(context)

    def make_job(self, context):
        from ..core.errors import InputError
        from ..core.synthetic.config import SurveyConfig

        if not self.directory:
            raise InputError(None, "Choose a folder for the demo survey")
        folder = os.path.normpath(bpy.path.abspath(self.directory))
        config = SurveyConfig.preset(self.size, seed=self.seed, noise=self.noise)
        check_demo_target(folder)
        size = self.size

        def work(progress, cancel):
            return generate_atomically(folder, config, progress, cancel)

        def finish(_ctx, _survey_path):
            self.report({"INFO"}, f"Demo survey ({size}) written to {folder}")
            return {"FINISHED"}

        return Job(work, "Demo survey"), finish


def demo_folder(size: str, seed: int, noise: bool, directory: str = "") -> str:
    """Where *load_demo* writes a demo survey.

    ``directory`` if given; else the extension's user folder (``demo/<size>-seed<seed>``) when
    running as an installed extension, else the temporary folder.
    """
    leaf = f"{size}-seed{seed}" + ("" if noise else "-nonoise")
    if directory:
        return os.path.join(bpy.path.abspath(directory), leaf)
    package = __package__.rpartition(".")[0]  # the extension package (bl_ext.<repo>.spectral_brdf)
    if package.startswith("bl_ext."):
        return bpy.utils.extension_path_user(package, path=os.path.join("demo", leaf), create=True)
    import tempfile

    return os.path.join(tempfile.gettempdir(), "spectral_brdf_demo", leaf)


def demo_is_current(folder: str, config) -> bool:
    """True if ``folder`` already holds the demo survey of exactly this configuration."""
    import dataclasses

    from ..core.synthetic.generate import GENERATOR_VERSION

    generator = _demo_generator(folder)
    if generator is None:
        return False
    wanted = {k: (list(v) if isinstance(v, tuple) else v)
              for k, v in dataclasses.asdict(config).items()}
    return generator.get("version") == GENERATOR_VERSION and generator.get("config") == wanted


def frame_survey(context) -> bool:
    """Frame everything in each 3D Viewport of the screen; False when there is none."""
    screen = getattr(context, "screen", None)
    framed = False
    for area in (screen.areas if screen is not None else ()):
        if area.type != "VIEW_3D":
            continue
        region = next((r for r in area.regions if r.type == "WINDOW"), None)
        if region is None:
            continue
        with context.temp_override(area=area, region=region):
            bpy.ops.view3d.view_all(center=False)
        framed = True
    return framed


def generate_atomically(folder: str, config, progress, cancel) -> str:
    """Write the demo survey into a hidden sibling folder and rename it to ``folder`` at the
    end, so a cancel (or a failure) leaves no half-written survey. Returns survey.toml's path.

    An existing ``folder`` is replaced only if :func:`check_demo_target` allows it.
    """
    import shutil

    from ..core import folders
    from ..core.errors import InputError
    from ..core.pipeline import Cancelled
    from ..core.synthetic.generate import generate_survey

    check_demo_target(folder)
    parent = os.path.dirname(os.path.abspath(folder))
    name = os.path.basename(folder)
    try:
        os.makedirs(parent, exist_ok=True)
        folders.remove_stale_scratch(parent, name)  # of a Blender killed while generating
        tmp = str(folders.make_scratch(parent, f".{name}.partial-"))
    except OSError as exc:
        raise InputError(folder, f"cannot create the folder: {exc.strerror or exc}") from None
    steps = [0]

    def say(message):
        if cancel():
            raise Cancelled("cancelled")
        steps[0] += 1
        progress(min(0.95, 0.15 * steps[0]), message)

    try:
        generate_survey(tmp, config, progress=say)
        os.remove(os.path.join(tmp, folders.LOCK_NAME))
        if os.path.isdir(folder):
            shutil.rmtree(folder)
        os.replace(tmp, folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return os.path.join(folder, "survey.toml")


class SPECTRAL_BRDF_OT_load_demo(JobOperator, bpy.types.Operator):
    """Generate the synthetic ground-truth survey (or reuse it) and import it into the scene.

    Writes it into the extension's user folder (or a temporary folder), imports it with
    Import Survey and frames it in the viewport. Esc cancels the generation
    """

    bl_idname = "spectral_brdf.load_demo"
    bl_description = ("Generate the synthetic ground-truth survey (or reuse it), import it and "
                      "frame it in the viewport. Esc cancels the generation")
    bl_label = "Load Demo Survey"
    bl_options = {"REGISTER", "UNDO"}
    job_kind = "demo"
    busy_message = "The demo survey is already loading"

    size: _size_property((_TINY, _DEMO), "tiny")
    seed: _seed_property()
    noise: _noise_property()
    directory: bpy.props.StringProperty(
        name="Folder", subtype="DIR_PATH", default="",
        description="Parent folder of the demo survey; empty: the extension's user folder")
    regenerate: bpy.props.BoolProperty(
        name="Regenerate", default=False,
        description="Write the survey again even if the folder already holds it")

    @classmethod
    def poll(cls, context):
        if getattr(context.scene, "spectral_brdf", None) is None:
            cls.poll_message_set("The Spectral BRDF scene settings are missing")
            return False
        return cls.poll_idle()

    def make_job(self, context):
        from ..core.synthetic.config import SurveyConfig

        config = SurveyConfig.preset(self.size, seed=self.seed, noise=self.noise)
        folder = demo_folder(self.size, self.seed, self.noise, self.directory)
        reuse = not self.regenerate and demo_is_current(folder, config)
        size = self.size

        def work(progress, cancel):
            if reuse:
                return os.path.join(folder, "survey.toml")
            return generate_atomically(folder, config, progress, cancel)

        def finish(ctx, survey_path):
            import_survey(survey_path)
            frame_survey(ctx)
            self.report({"INFO"}, f"Demo survey ({size}) loaded from {survey_path}")
            return {"FINISHED"}

        return Job(work, "Demo survey"), finish
