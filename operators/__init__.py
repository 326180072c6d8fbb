# SPDX-License-Identifier: GPL-3.0-or-later
"""Blender operators (bpy allowed here). Each module holds the operators of one workflow step."""
