# SPDX-License-Identifier: GPL-3.0-or-later
"""``spectral-brdf info FILE``: what the readers see in a data file."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from . import envi
from .guard import regular_file
from .cube import ENVI_DATA_SUFFIXES, GEOTIFF_SUFFIXES, SpectralCube, open_cube
from .pointcloud import POINT_CLOUD_SUFFIXES, PointCloud, read_point_cloud
from .spectra import SpectralLibrary, Spectrum, read_envi_library, read_spectrum

__all__ = ["describe", "describe_cube", "describe_point_cloud", "describe_library",
           "describe_spectrum"]

_MAX_NAMES = 8


def describe(path) -> str:
    """A multi-line description of a cube, point cloud, spectral library or spectrum.

    Dispatch by suffix: ENVI .hdr/.img/.raw/.bil/.bsq/.bip/.dat/.sli (or any file with a
    .hdr beside it), .tif/.tiff, .las/.laz/.ply/.xyz/.pts, .csv/.txt (two columns or an
    ECOSTRESS header: a spectrum; three or more columns: a point cloud).

    Raises
    ------
    InputError
        Missing file, unknown suffix, or whatever the reader finds wrong.
    """
    p = regular_file(path, "data file")
    suffix = p.suffix.lower()
    if suffix in GEOTIFF_SUFFIXES:
        with open_cube(p) as cube:
            return describe_cube(cube)
    if suffix in POINT_CLOUD_SUFFIXES and suffix not in (".csv", ".txt"):
        return describe_point_cloud(read_point_cloud(p))
    if suffix in (".csv", ".txt"):
        if _text_columns(p) >= 3:
            return describe_point_cloud(read_point_cloud(p))
        return describe_spectrum(read_spectrum(p))
    has_header = suffix == ".hdr" or _has_sibling_header(p)
    if suffix in ENVI_DATA_SUFFIXES + (".hdr",) or has_header:
        header = envi.read_header(p)
        if header.is_library:
            return describe_library(read_envi_library(p), header)
        with open_cube(p) as cube:
            return describe_cube(cube)
    raise InputError(p, f"unknown file type {p.suffix or '(no suffix)'!r}: expected ENVI "
                        "(.hdr), GeoTIFF, LAS/LAZ, PLY, XYZ/CSV or a spectrum file")


def _has_sibling_header(p: Path) -> bool:
    return any(c.is_file() for c in (p.with_name(p.name + ".hdr"), p.with_suffix(".hdr"),
                                     p.with_name(p.name + ".HDR"), p.with_suffix(".HDR")))


def _text_columns(p: Path) -> int:
    """Columns of the first numeric line (0 for an ECOSTRESS-style header)."""
    try:
        with open(p, "r", encoding="utf-8", errors="replace") as fh:
            for i, line in enumerate(fh):
                s = line.strip()
                if not s or s.startswith("#"):
                    continue
                if s.split()[0].endswith(":"):
                    return 0  # "Name: ..." header of a library spectrum
                delim = "," if "," in s else (";" if ";" in s else None)
                tokens = [t for t in (s.split(delim) if delim else s.split()) if t.strip()]
                try:
                    [float(t) for t in tokens]
                except ValueError:
                    if i > 0:
                        return 0
                    continue  # a header line naming the columns
                return len(tokens)
    except OSError as exc:
        raise InputError(p, f"cannot read: {exc.strerror or exc}") from None
    return 0


def _range(values: np.ndarray | None, unit: str) -> str:
    if values is None or values.size == 0:
        return "none"
    return f"{np.nanmin(values):.6g}-{np.nanmax(values):.6g} {unit}"


def describe_cube(cube: SpectralCube) -> str:
    """Dimensions, bands, wavelengths, storage, scaling, ignore value and map transform."""
    m = cube.metadata
    lines = [f"{cube.path}: {m.get('format', 'cube')} cube"]
    if m.get("format") == "ENVI":
        lines.append(f"  header: {m.get('header')}   data file: {m.get('data_file')}")
        lines.append(f"  file type: {m.get('file_type')}")
    lines.append(f"  dimensions: {cube.lines} lines x {cube.samples} samples x {cube.bands} bands")
    order = "big-endian" if cube.dtype.byteorder == ">" else "little-endian"
    dt = f"{cube.dtype.name}"
    if m.get("format") == "ENVI":
        dt = f"data type {m.get('data_type')} ({cube.dtype.name}), byte order {m.get('byte_order')}"
    lines.append(f"  interleave: {cube.interleave}; {dt} ({order})")
    if m.get("format") == "GeoTIFF":
        lines.append(f"  storage: {m.get('storage')}, {m.get('segments')} segments, "
                     f"planar {m.get('planar')}")
    if cube.wavelengths_nm is not None:
        lines.append(f"  wavelengths: {_range(cube.wavelengths_nm, 'nm')} over {cube.bands} bands "
                     f"({m.get('wavelength_rule')})")
    else:
        lines.append(f"  wavelengths: none ({m.get('wavelength_rule', 'not given')})")
    if cube.fwhm_nm is not None:
        lines.append(f"  fwhm: {_range(cube.fwhm_nm, 'nm')}")
    if cube.bad_bands is not None:
        lines.append(f"  bad bands: {int(np.count_nonzero(cube.bad_bands))} of {cube.bands}")
    scale = cube.scale if np.ndim(cube.scale) == 0 else f"per band {_range(np.asarray(cube.scale), '')}"
    offset = cube.offset if np.ndim(cube.offset) == 0 else "per band"
    lines.append(f"  scale: physical = raw / {scale}" + (f" + {offset}" if np.any(np.asarray(cube.offset) != 0) else ""))
    lines.append(f"  ignore value: {'none' if cube.ignore_value is None else f'{cube.ignore_value:g} (read as NaN)'}")
    t = cube.transform
    if t is None:
        lines.append("  map transform: none")
    else:
        gt = ", ".join(f"{v:.10g}" for v in t.to_gdal())
        sx, sy = t.pixel_size_m
        kind = "north-up" if t.is_north_up else f"rotated {t.rotation_deg:.6g} deg"
        lines.append(f"  map transform (GDAL order): ({gt})")
        lines.append(f"  pixel size: {sx:.6g} x {sy:.6g} map units, {kind}")
        if m.get("epsg"):
            lines.append(f"  CRS: EPSG:{m['epsg']} {m.get('crs_name', '')}".rstrip())
        if m.get("map_info"):
            lines.append(f"  map info: {m['map_info']}")
    if cube.band_names and len(cube.band_names) > 0:
        shown = ", ".join(cube.band_names[:3])
        lines.append(f"  band names: {shown}{', ...' if len(cube.band_names) > 3 else ''}")
    for w in m.get("warnings", []):
        lines.append(f"  note: {w}")
    return "\n".join(lines)


def describe_point_cloud(cloud: PointCloud) -> str:
    """Point count, fields, colour rule, classes and world bounds."""
    m = cloud.metadata
    lo, hi = cloud.bounds_world()
    out = [f"{cloud.path}: {m.get('format', 'point cloud')} point cloud"]
    if "point_format" in m:
        out.append(f"  LAS version {m['version']}, point format {m['point_format']}, "
                   f"scales {m['scales']}, offsets {m['offsets']}")
    out.append(f"  points: {cloud.count:,}")
    have = ["x", "y", "z"]
    if cloud.rgb is not None:
        have.append("rgb")
    if cloud.normals is not None:
        have.append("normals")
    if cloud.classification is not None:
        have.append("classification")
    out.append(f"  fields read: {', '.join(have)}   (file fields: {', '.join(map(str, m.get('fields', [])))})")
    out.append("  bounds min: " + ", ".join(f"{v:.3f}" for v in lo))
    out.append("  bounds max: " + ", ".join(f"{v:.3f}" for v in hi))
    out.append("  extent: " + " x ".join(f"{v:.3f}" for v in hi - lo))
    if cloud.rgb is not None:
        out.append(f"  colour: {m.get('rgb_rule', '')}; range "
                   + ", ".join(f"{c} {cloud.rgb[:, i].min():.3f}-{cloud.rgb[:, i].max():.3f}"
                               for i, c in enumerate("RGB")))
    if cloud.classification is not None:
        classes, counts = np.unique(cloud.classification, return_counts=True)
        out.append("  classes: " + ", ".join(f"{c} ({n:,})" for c, n in zip(classes, counts)))
    if m.get("crs"):
        out.append(f"  CRS: {str(m['crs'])[:120]}")
    return "\n".join(out)


def describe_library(lib: SpectralLibrary, header: envi.EnviHeader | None = None) -> str:
    """Spectra count, bands, wavelength range, scale rule and the first names."""
    out = [f"{lib.path}: ENVI spectral library"]
    if header is not None:
        out.append(f"  data type {header.data_type} ({header.dtype.name}), interleave "
                   f"{header.interleave}, byte order {header.byte_order}")
    out.append(f"  spectra: {len(lib)} x {lib.wavelengths_nm.size} bands")
    out.append(f"  wavelengths: {_range(lib.wavelengths_nm, 'nm')} "
               f"({lib.metadata.get('wavelength_rule', '')})")
    out.append(f"  reflectance: {_range(lib.reflectance, '')}after scaling ({lib.scale_rule})")
    names = ", ".join(lib.names[:_MAX_NAMES])
    more = f", ... ({len(lib) - _MAX_NAMES} more)" if len(lib) > _MAX_NAMES else ""
    out.append(f"  names: {names}{more}")
    return "\n".join(out)


def describe_spectrum(s: Spectrum) -> str:
    """Name, sample count, wavelength range and scale rule of one spectrum."""
    out = [f"{s.path}: {s.metadata.get('format', '')} spectrum {s.name!r}"]
    out.append(f"  values: {s.wavelengths_nm.size}")
    out.append(f"  wavelengths: {_range(s.wavelengths_nm, 'nm')} ({s.metadata.get('wavelength_rule', '')})")
    out.append(f"  reflectance: {_range(s.reflectance, '')}after scaling ({s.scale_rule})")
    return "\n".join(out)
