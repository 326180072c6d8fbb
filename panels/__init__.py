# SPDX-License-Identifier: GPL-3.0-or-later
"""Blender panels (bpy allowed here): the 3D Viewport sidebar tab and its sub-panels."""
