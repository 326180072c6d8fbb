# SPDX-License-Identifier: GPL-3.0-or-later
"""Batch mode: ``blender --background --command spectral_brdf run survey.toml --out DIR
--blend scene.blend``.

``core.cli`` runs the pipeline exactly as the console script does, then calls the
``save_blend`` hook below (``blender_registration.cli_command`` passes it): a fresh empty scene,
the survey imported with the importer operators, the results attached (summary, material
counts, every figure as a packed image, the label maps on the swath planes), and the .blend
saved atomically (written under a temporary name in the target folder, then renamed).
"""

from __future__ import annotations

import os
import uuid

import bpy

from ..core.errors import InputError


def save_blend(survey_path, out_dir, blend_path) -> str:
    """The ``save_blend`` hook of ``spectral-brdf run --blend``.

    Parameters
    ----------
    survey_path : path
        The survey.toml the pipeline ran.
    out_dir : path
        Its results folder (already written).
    blend_path : path
        The .blend to write (replaced if it exists).

    Returns
    -------
    str
        The absolute path of the saved .blend.

    Raises
    ------
    InputError
        The .blend's folder does not exist, or the importer refused the survey.
    """
    from ..core.io.survey import load_survey
    from .pipeline_ops import attach_results, import_survey

    blend = os.path.abspath(os.fspath(blend_path))
    folder = os.path.dirname(blend)
    if not os.path.isdir(folder):
        raise InputError(blend_path, "the folder of the .blend does not exist")
    if not blend.lower().endswith(".blend"):
        raise InputError(blend_path, "the scene file must end in .blend")
    survey_file = os.path.abspath(os.fspath(survey_path))
    survey = load_survey(survey_file)

    # A fresh, empty file (registered add-ons stay registered).
    bpy.ops.wm.read_homefile(use_empty=True)
    context = bpy.context
    import_survey(survey_file)
    attach_results(context, os.path.abspath(os.fspath(out_dir)), survey, pack_images=True)

    # A fresh name (not a pre-created file: Blender would back that up as .blend1).
    tmp = os.path.join(folder, f".{os.path.basename(blend)}.{uuid.uuid4().hex}.partial.blend")
    try:
        # copy=True: the session keeps no reference to the temporary name; relative paths are
        # remapped for the folder, which is the final one.
        bpy.ops.wm.save_as_mainfile(filepath=tmp, copy=True, check_existing=False)
        os.replace(tmp, blend)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return blend
