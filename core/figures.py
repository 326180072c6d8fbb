# SPDX-License-Identifier: GPL-3.0-or-later
"""The paper's Figure 9 (coverage heat maps) and Figure 10 (BRDF at one band) as PNG images.

Drawn with pillow, no matplotlib. One panel per theta_i range, side by side, left to right in
increasing theta_i. Inside a panel the x axis is theta_o (0-90 deg, left to right) and the y
axis phi_o (0-360 deg, *bottom to top*, as in a plot), one square cell of ``cell_px`` pixels
per BRDF cell. :func:`panel_layout` gives the pixel box of every cell, so tests (and anyone
post-processing the images) can read cell colours back exactly.

Colours are deterministic: the cell fill is :func:`colormap` of the normalised value (five
anchor colours of the viridis map, linearly interpolated in sRGB, then rounded), empty cells of
the BRDF map are :data:`EMPTY_RGB`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw, ImageFont

# Viridis (CC0, van der Walt & Smith) sampled at 0, 0.25, 0.5, 0.75, 1.
_ANCHORS = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]],
                    dtype=np.float64)
EMPTY_RGB = (128, 128, 128)  # BRDF cells without samples
BACKGROUND_RGB = (255, 255, 255)
TEXT_RGB = (0, 0, 0)
COVERAGE_VMAX = 10  # Fig. 9: the scale is 0-10 samples per cell


def colormap(values) -> np.ndarray:
    """Map values in [0, 1] (clipped; NaN -> 0) to uint8 sRGB, shape ``values.shape + (3,)``."""
    v = np.nan_to_num(np.clip(np.asarray(values, dtype=np.float64), 0.0, 1.0), nan=0.0)
    x = v * (len(_ANCHORS) - 1)
    lo = np.minimum(np.floor(x).astype(int), len(_ANCHORS) - 2)
    frac = (x - lo)[..., None]
    rgb = _ANCHORS[lo] * (1.0 - frac) + _ANCHORS[lo + 1] * frac
    return np.rint(rgb).astype(np.uint8)


@dataclass(frozen=True)
class PanelLayout:
    """Pixel geometry of a multi-panel heat map (see the module docstring for the axes)."""

    panels: int
    theta_o_bins: int
    phi_o_bins: int
    cell_px: int = 12
    margin_left: int = 44
    margin_top: int = 34
    margin_bottom: int = 40
    gap: int = 18
    colorbar_gap: int = 16
    colorbar_width: int = 14
    colorbar_label_width: int = 52

    @property
    def panel_width(self) -> int:
        return self.theta_o_bins * self.cell_px

    @property
    def panel_height(self) -> int:
        return self.phi_o_bins * self.cell_px

    def panel_origin(self, i: int) -> tuple[int, int]:
        """Upper-left pixel of panel ``i``."""
        return self.margin_left + i * (self.panel_width + self.gap), self.margin_top

    def cell_box(self, i: int, t: int, p: int) -> tuple[int, int, int, int]:
        """Pixel box ``(x0, y0, x1, y1)`` (x1, y1 exclusive) of cell theta_o ``t``, phi_o ``p``
        in panel ``i``; phi_o bin 0 is the bottom row."""
        x0, y0 = self.panel_origin(i)
        x = x0 + t * self.cell_px
        y = y0 + (self.phi_o_bins - 1 - p) * self.cell_px
        return x, y, x + self.cell_px, y + self.cell_px

    def cell_centre(self, i: int, t: int, p: int) -> tuple[int, int]:
        x0, y0, x1, y1 = self.cell_box(i, t, p)
        return (x0 + x1) // 2, (y0 + y1) // 2

    @property
    def colorbar_box(self) -> tuple[int, int, int, int]:
        x0 = self.panel_origin(self.panels - 1)[0] + self.panel_width + self.colorbar_gap
        return x0, self.margin_top, x0 + self.colorbar_width, self.margin_top + self.panel_height

    @property
    def size(self) -> tuple[int, int]:
        width = self.colorbar_box[2] + self.colorbar_label_width
        return width, self.margin_top + self.panel_height + self.margin_bottom


def panel_layout(grid_shape, cell_px: int = 12) -> PanelLayout:
    """Layout for a count grid of shape ``(I, T, P)``."""
    panels, theta_o_bins, phi_o_bins = (int(n) for n in grid_shape[:3])
    return PanelLayout(panels, theta_o_bins, phi_o_bins, cell_px=cell_px)


def nearest_band(wavelengths_nm, target_nm: float) -> int:
    """Index of the band nearest ``target_nm`` (the first one on a tie)."""
    wl = np.asarray(wavelengths_nm, dtype=np.float64)
    if wl.size == 0:
        raise ValueError("no bands")
    return int(np.argmin(np.abs(wl - float(target_nm))))


def _font():
    return ImageFont.load_default()


def _draw_panels(rgb_cells: np.ndarray, layout: PanelLayout, theta_i_edges_deg, title: str,
                 bar_rgb: np.ndarray, bar_labels: list[tuple[float, str]]) -> Image.Image:
    """rgb_cells: (I, T, P, 3) uint8 fill of every cell."""
    width, height = layout.size
    canvas = np.empty((height, width, 3), dtype=np.uint8)
    canvas[...] = BACKGROUND_RGB
    c = layout.cell_px
    for i in range(layout.panels):
        x0, y0 = layout.panel_origin(i)
        # (T, P, 3) -> image rows from phi_o high (top) to low, columns theta_o, each cell c x c.
        block = np.repeat(np.repeat(rgb_cells[i].transpose(1, 0, 2)[::-1], c, axis=0), c, axis=1)
        canvas[y0:y0 + layout.panel_height, x0:x0 + layout.panel_width] = block
    bx0, by0, bx1, by1 = layout.colorbar_box
    # bar_rgb runs bottom (low) to top (high), one row per pixel of the bar.
    canvas[by0:by1, bx0:bx1] = bar_rgb[::-1, None, :]

    image = Image.fromarray(canvas, "RGB")
    draw = ImageDraw.Draw(image)
    font = _font()
    draw.text((layout.margin_left, 2), title, fill=TEXT_RGB, font=font)
    edges = [float(e) for e in theta_i_edges_deg]
    for i in range(layout.panels):
        x0, y0 = layout.panel_origin(i)
        draw.text((x0, y0 - 14), f"theta_i {edges[i]:g}-{edges[i + 1]:g}", fill=TEXT_RGB, font=font)
        draw.rectangle([x0 - 1, y0 - 1, x0 + layout.panel_width, y0 + layout.panel_height],
                       outline=TEXT_RGB)
        ybase = y0 + layout.panel_height + 2
        draw.text((x0, ybase), "0", fill=TEXT_RGB, font=font)
        draw.text((x0 + layout.panel_width - 12, ybase), "90", fill=TEXT_RGB, font=font)
        draw.text((x0 + layout.panel_width // 2 - 20, ybase + 12), "theta_o", fill=TEXT_RGB, font=font)
    x0, y0 = layout.panel_origin(0)
    draw.text((2, y0), "360", fill=TEXT_RGB, font=font)
    draw.text((2, y0 + layout.panel_height // 2 - 6), "phi_o", fill=TEXT_RGB, font=font)
    draw.text((2, y0 + layout.panel_height - 11), "0", fill=TEXT_RGB, font=font)
    draw.rectangle([bx0 - 1, by0 - 1, bx1, by1], outline=TEXT_RGB)
    for fraction, label in bar_labels:
        y = int(round(by1 - fraction * (by1 - by0)))
        draw.text((bx1 + 4, min(max(y - 6, by0 - 6), by1 - 6)), label, fill=TEXT_RGB, font=font)
    return image


def _bar(layout: PanelLayout) -> np.ndarray:
    n = layout.panel_height
    return colormap((np.arange(n) + 0.5) / n)


def coverage_image(count, theta_i_edges_deg, vmax: int = COVERAGE_VMAX, cell_px: int = 12,
                   title: str = "samples per cell") -> Image.Image:
    """Figure 9: per theta_i range, a theta_o x phi_o heat map of sample counts.

    Parameters
    ----------
    count : array_like (I, T, P) int
    theta_i_edges_deg : array_like (I+1,)
    vmax : int
        Counts >= vmax get the top colour (the paper's scale is 0-10).

    Returns
    -------
    PIL.Image.Image (RGB); cell colour ``colormap(min(count, vmax) / vmax)``.
    """
    count = np.asarray(count)
    if count.ndim != 3 or len(theta_i_edges_deg) != count.shape[0] + 1:
        raise ValueError(f"count {count.shape} does not match {len(theta_i_edges_deg)} theta_i edges")
    layout = panel_layout(count.shape, cell_px)
    cells = colormap(np.minimum(count, vmax) / float(vmax))
    labels = [(0.0, "0"), (0.5, f"{vmax / 2:g}"), (1.0, f">={vmax:g}")]
    return _draw_panels(cells, layout, theta_i_edges_deg, title, _bar(layout), labels)


def brdf_band_image(mean, count, wavelengths_nm, theta_i_edges_deg, report_band_nm: float = 661.0,
                    vmax: float | None = None, cell_px: int = 12,
                    title: str | None = None) -> tuple[Image.Image, int, float]:
    """Figure 10: the mean BRDF of every cell at the band nearest ``report_band_nm``.

    The colour scale runs from 0 to ``vmax`` (default: the largest finite value of that band
    over all non-empty cells of all panels, so panels compare); cells without samples (count
    0) or with a non-finite mean are :data:`EMPTY_RGB`.

    Returns
    -------
    (image, band_index, vmax)
    """
    mean = np.asarray(mean, dtype=np.float64)
    count = np.asarray(count)
    if mean.shape[:3] != count.shape or mean.ndim != 4:
        raise ValueError(f"mean {mean.shape} does not match count {count.shape}")
    band = nearest_band(wavelengths_nm, report_band_nm)
    values = mean[..., band]
    filled = (count > 0) & np.isfinite(values)
    if vmax is None:
        vmax = float(values[filled].max()) if filled.any() else 0.0
        if not vmax > 0.0:
            vmax = 1.0
    cells = colormap(values / vmax)
    cells[~filled] = EMPTY_RGB
    layout = panel_layout(count.shape, cell_px)
    wl = float(np.asarray(wavelengths_nm)[band])
    if title is None:
        title = f"BRDF (1/sr) at {wl:.1f} nm (band {band}); grey: no samples"
    labels = [(0.0, "0"), (1.0, f"{vmax:.3g}")]
    return _draw_panels(cells, layout, theta_i_edges_deg, title, _bar(layout), labels), band, vmax
