# SPDX-License-Identifier: GPL-3.0-or-later
"""Multi-band GeoTIFF cubes through tifffile, with the SpectralCube interface.

* Bands: the ``SamplesPerPixel`` of the first image (GDAL's model); further pages
  (overviews, masks) are ignored, but a second full-resolution image of the same size (a
  band-per-page stack) is an InputError rather than silently dropped bands.
* Band wavelengths/FWHM/bad bands, scale and offset from the GDAL metadata XML (tag 42112):
  per-band ``<Item name="wavelength" sample="i">`` with ``wavelength_units`` (as the EnMAP
  tiles have), or a dataset-level ``{a, b, ...}`` list (ENVI domain). GDAL's ``SCALE`` item
  multiplies; this project's ``scale`` divides, so ``scale = 1 / SCALE``.
* Geotransform from ModelPixelScale + ModelTiepoint or ModelTransformation;
  PixelIsPoint rasters are shifted by half a pixel to the corner convention, as GDAL does.
* Nodata from GDAL_NODATA (tag 42113).
* Reading: when the image is uncompressed and its strips are contiguous, tifffile's
  memory map is kept as ``raw`` (and used by ``read_pixels``) while rows are read with
  positioned reads from the file at the offset of that map (see ``cube.pread_rows``), so a
  row stream does not grow the resident set. Otherwise (compressed, tiled, or strips out of order)
  only the strips/tiles that cover the requested rows (and, for planar-separate files, only
  the requested band planes) are read and decoded with tifffile; ``raw`` is None.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from ..errors import InputError
from . import georef
from .cube import SpectralCube
from .envi import to_nanometres
from .guard import captured_log, library_errors, regular_file

__all__ = ["GeoTiffCube", "open_geotiff", "read_gdal_metadata"]

TAG_GDAL_METADATA = 42112
TAG_GDAL_NODATA = 42113
TAG_PIXEL_SCALE = 33550
TAG_TIEPOINT = 33922
TAG_TRANSFORMATION = 34264


def read_gdal_metadata(xml_text: str | None) -> tuple[dict, dict[int, dict]]:
    """Parse GDAL's metadata XML into (dataset items, {band index: items}).

    Item names are lower-cased; an item with a ``role`` (GDAL's scale/offset/description)
    is stored under the role name.
    """
    dataset: dict = {}
    per_band: dict[int, dict] = {}
    if not xml_text:
        return dataset, per_band
    if isinstance(xml_text, bytes):  # tifffile gives bytes when the tag is not ASCII text
        xml_text = xml_text.decode("utf-8")
    root = ET.fromstring(xml_text.strip().strip("\x00"))
    for item in root.iter("Item"):
        name = (item.get("role") or item.get("name") or "").strip().lower()
        value = (item.text or "").strip()
        sample = item.get("sample")
        if sample is None:
            dataset[name] = value
        else:
            per_band.setdefault(int(sample), {})[name] = value
    return dataset, per_band


def _parse_list(text: str) -> list[str]:
    return [v.strip() for v in text.strip().strip("{}").split(",") if v.strip()]


class GeoTiffCube(SpectralCube):
    """A GeoTIFF cube (see :class:`cube.SpectralCube`); ``storage`` says how rows are read."""

    def __init__(self, path: Path):
        super().__init__()
        import tifffile

        self.path = Path(path)
        # tifffile logs damage (bad tag offsets, missing strip tags) instead of raising; what it
        # logs while the file is opened makes the file unreadable: one InputError line.
        with captured_log("tifffile") as damage:
            try:
                with library_errors(self.path, "TIFF file", parsing=True):
                    self._tif = tifffile.TiffFile(str(self.path))
            except ValueError as exc:
                raise InputError(self.path, f"not a readable TIFF file ({exc})") from None
            try:
                with library_errors(self.path, "TIFF file"):
                    if damage:
                        raise InputError(self.path, f"not a readable TIFF file: damaged "
                                                    f"({len(damage)} problems; first: "
                                                    f"{damage[0][:160]})")
                    self._check_extent()
                    self._init_from_page()
            except BaseException:
                if getattr(self, "_tif", None) is not None:
                    self._tif.close()
                    self._tif = None
                raise

    def _check_extent(self) -> None:
        """Refuse an image whose strips/tiles end beyond the file (a truncated TIFF), before
        any of them is mapped or read."""
        tif = self._tif
        if not tif.pages:
            return
        page = tif.pages[0]
        offsets = np.asarray(page.dataoffsets, dtype=np.int64)
        counts = np.asarray(page.databytecounts, dtype=np.int64)
        if offsets.size == 0 or offsets.size != counts.size:
            raise InputError(self.path, "damaged TIFF file (the image has no strip or tile "
                                        "offsets)")
        size = self.path.stat().st_size
        end = int((offsets + counts).max())
        if end > size:
            raise InputError(self.path, f"TIFF image data ends at byte {end:,} but the file has "
                                        f"{size:,} bytes: the file is truncated")

    def _init_from_page(self) -> None:
        import tifffile

        tif = self._tif
        if not tif.pages:
            raise InputError(self.path, "not a readable TIFF file (it has no image)")
        page = tif.pages[0]
        self._page = page
        self._refuse_page_stack(tif, page)
        if page.dtype is None:
            raise InputError(self.path, "TIFF sample format/bit depth is not supported")
        if getattr(page, "imagedepth", 1) > 1:
            raise InputError(self.path, "volumetric (3-D) TIFF images are not supported")
        try:  # tag values of the wrong count arrive here as tuples
            sep, _depth, length, width, contig = (int(v) for v in page.shaped)
        except (TypeError, ValueError):
            raise InputError(self.path, f"TIFF image size tags are malformed ({page.shaped!r})") \
                from None
        self.lines, self.samples = length, width
        self._separate = sep > 1 or (page.planarconfig == 2)
        self.bands = int(sep if self._separate else contig)
        if min(self.lines, self.samples, self.bands) < 1:
            raise InputError(self.path, f"TIFF image is {self.lines} x {self.samples} px x "
                                        f"{self.bands} bands: nothing to read")
        self.interleave = "bsq" if self._separate and self.bands > 1 else "bip"
        self.dtype = np.dtype(page.dtype)

        tags = page.tags
        xml = tags[TAG_GDAL_METADATA].value if TAG_GDAL_METADATA in tags else None
        try:
            dataset, per_band = read_gdal_metadata(xml)
        except ET.ParseError as exc:
            raise InputError(self.path, f"GDAL metadata (tag 42112) is not valid XML ({exc})") from None
        except UnicodeDecodeError:
            raise InputError(self.path, "GDAL metadata (tag 42112) is not UTF-8 text") from None
        except ValueError as exc:  # int(sample) of a damaged per-band item
            raise InputError(self.path, f"GDAL metadata (tag 42112) is malformed ({exc})") from None
        self._set_band_metadata(dataset, per_band)
        self.ignore_value = None
        if TAG_GDAL_NODATA in tags:
            text = str(tags[TAG_GDAL_NODATA].value).strip().strip("\x00").strip()
            try:
                self.ignore_value = float(text)
            except ValueError:
                raise InputError(self.path, f"GDAL_NODATA (tag 42113) is not a number: {text!r}") from None
        self.transform = self._read_transform(tags)

        geo = self._geokeys()
        self.metadata.update({
            "format": "GeoTIFF",
            "compression": getattr(page.compression, "name", str(page.compression)),
            "planar": "separate" if self._separate else "contig",
            "tiled": bool(page.is_tiled),
            "segments": len(page.dataoffsets),
            "gdal_metadata": dataset,
        })
        epsg = geo.get("ProjectedCSTypeGeoKey") or geo.get("GeographicTypeGeoKey")
        if epsg is not None:
            try:
                self.metadata["epsg"] = int(epsg)
            except (TypeError, ValueError):
                raise InputError(self.path, f"GeoKey CRS code {epsg!r} is not an EPSG number") \
                    from None
        if geo.get("GTCitationGeoKey"):
            self.metadata["crs_name"] = str(geo["GTCitationGeoKey"])

        if page.is_memmappable:
            try:
                mm = tifffile.memmap(str(self.path), page=0, mode="r")
            except (ValueError, OSError) as exc:  # mmap beyond the end of the file
                raise InputError(self.path, f"cannot map the TIFF image data ({exc})") from None
            data_offset, disk_dtype = int(mm.offset), mm.dtype  # dtype with the file's byte order
            if mm.ndim == 2:
                mm = mm.reshape(mm.shape[0], mm.shape[1], 1)
            self.raw = mm
            self.storage = "memmap"
            tif.close()
            self._tif = None
            L, S, B = self.shape
            layout = {"bip": (L, S, B), "bsq": (B, L, S)}[self.interleave]
            if mm.shape == layout:
                # one contiguous block in disk layout: rows are read with positioned reads
                self._open_positioned(self.path, data_offset, disk_dtype)
        else:
            self.raw = None
            kind = "tiles" if page.is_tiled else "strips"
            self.storage = f"{kind} ({self.metadata['compression'].lower()})"
        self.metadata["storage"] = self.storage

    def _geokeys(self) -> dict:
        """tifffile's GeoKey directory, parsed on access (a damaged one is one line)."""
        if not self._page.is_geotiff:
            return {}
        with library_errors(self.path, "GeoTIFF file (GeoKey directory)", parsing=True):
            return self._tif.geotiff_metadata or {}

    def _refuse_page_stack(self, tif, page) -> None:
        """A second full-resolution image of the first one's size is a band-per-page stack
        (ImageJ, some camera software): reading the first page alone would silently drop
        bands, so it is an error. Overviews and masks (NewSubfileType bits 0 and 2) are fine."""
        size = (page.imagelength, page.imagewidth)
        for other in tif.pages[1:]:
            if int(getattr(other, "subfiletype", 0) or 0) & 0b101:
                continue
            if (getattr(other, "imagelength", None), getattr(other, "imagewidth", None)) != size:
                continue
            raise InputError(self.path, f"has {len(tif.pages)} images of {size[0]} x {size[1]} "
                                        "px (a band per page?); only one multi-band image per "
                                        "file is read, as GDAL does: convert it to one image "
                                        "with all bands")

    # -- metadata ------------------------------------------------------------------------
    def _band_values(self, dataset: dict, per_band: dict, name: str,
                     dataset_list: bool = True) -> list[str] | None:
        vals = [per_band.get(i, {}).get(name) for i in range(self.bands)]
        have = sum(v is not None and v != "" for v in vals)
        if have == 0:
            if dataset_list and name in dataset:
                items = _parse_list(dataset[name])
                if len(items) != self.bands:
                    raise InputError(self.path, f"GDAL metadata '{name}' has {len(items)} values "
                                                f"but the file has {self.bands} bands")
                return items
            return None
        if have != self.bands:
            raise InputError(self.path, f"GDAL metadata gives '{name}' for {have} of "
                                        f"{self.bands} bands")
        return vals

    def _floats(self, values: list[str] | None, name: str) -> np.ndarray | None:
        if values is None:
            return None
        try:
            out = np.array([float(v) for v in values], dtype=np.float64)
        except ValueError:
            raise InputError(self.path, f"GDAL metadata '{name}' has a non-numeric value") from None
        if not np.isfinite(out).all():
            raise InputError(self.path, f"GDAL metadata '{name}' has a value that is not finite")
        return out

    def _set_band_metadata(self, dataset: dict, per_band: dict) -> None:
        wl = self._floats(self._band_values(dataset, per_band, "wavelength"), "wavelength")
        fwhm = self._floats(self._band_values(dataset, per_band, "fwhm"), "fwhm")
        units_list = self._band_values(dataset, per_band, "wavelength_units", dataset_list=False)
        units = units_list[0] if units_list else dataset.get("wavelength_units",
                                                             dataset.get("wavelength units"))
        if units_list and len(set(units_list)) > 1:
            raise InputError(self.path, "bands have different wavelength units")
        self.metadata["wavelength_units"] = units
        wl, fwhm, rule = to_nanometres(units, wl, fwhm, self.path)
        self.metadata["wavelength_rule"] = rule
        self.wavelengths_nm, self.fwhm_nm = wl, fwhm
        bbl = self._floats(self._band_values(dataset, per_band, "bbl"), "bbl")
        self.bad_bands = None if bbl is None else (bbl == 0)
        gain = self._floats(self._band_values(dataset, per_band, "scale"), "SCALE")
        off = self._floats(self._band_values(dataset, per_band, "offset"), "OFFSET")
        if gain is not None:
            if np.any(gain == 0):
                raise InputError(self.path, "GDAL metadata SCALE is zero for a band")
            with np.errstate(over="ignore"):
                s = 1.0 / gain
            if not np.isfinite(s).all():
                raise InputError(self.path, "GDAL metadata SCALE is too small for a band (1/SCALE "
                                            "overflows)")
            self.scale = float(s[0]) if np.all(s == s[0]) else s
        if off is not None:
            self.offset = float(off[0]) if np.all(off == off[0]) else off
        names = self._band_values(dataset, per_band, "description")
        self.band_names = names

    def _read_transform(self, tags) -> georef.Affine | None:
        if TAG_TRANSFORMATION in tags:
            m = np.asarray(tags[TAG_TRANSFORMATION].value, dtype=np.float64)
            if m.size != 16:
                raise InputError(self.path, "ModelTransformation tag must have 16 values")
            m = m.reshape(4, 4)
            t = georef.Affine(m[0, 3], m[0, 0], m[0, 1], m[1, 3], m[1, 0], m[1, 1])
        elif TAG_PIXEL_SCALE in tags and TAG_TIEPOINT in tags:
            scale = np.atleast_1d(np.asarray(tags[TAG_PIXEL_SCALE].value, dtype=np.float64))
            if scale.size < 2:
                raise InputError(self.path, "ModelPixelScale tag must have 3 values")
            sx, sy = float(scale[0]), float(scale[1])
            tp = [float(v) for v in np.atleast_1d(tags[TAG_TIEPOINT].value)]
            if len(tp) < 6:
                raise InputError(self.path, "ModelTiepoint tag must have 6 values")
            if len(tp) > 6:
                self.metadata["note"] = "several tiepoints (GCPs): first one used"
            i, j, x, y = tp[0], tp[1], tp[3], tp[4]
            t = georef.Affine(x - i * sx, sx, 0.0, y + j * sy, 0.0, -sy)
        else:
            return None
        geo = self._geokeys()
        try:
            raster_type = int(geo.get("GTRasterTypeGeoKey", 1))
        except (TypeError, ValueError):
            raise InputError(self.path, "GeoKey GTRasterTypeGeoKey is not 1 (area) or 2 "
                                        "(point)") from None
        if raster_type == 2:  # PixelIsPoint: tie at pixel centre
            t = t.shifted(-0.5, -0.5)
        try:
            return georef.check_invertible(t)
        except ValueError as exc:
            raise InputError(self.path, f"bad georeferencing tags: {exc}") from None

    # -- reading ---------------------------------------------------------------------------
    def _raw_rows(self, row0, row1, sel, idx, buffer=None):
        if self.raw is not None or self._fd is not None:
            return super()._raw_rows(row0, row1, sel, idx, buffer=buffer)
        if row1 == row0:
            return np.empty((0, self.samples, idx.size), self.dtype)
        return self._read_segments(row0, row1, idx)

    def _raw_pixels(self, rows, cols, sel, idx):
        if self.raw is not None:
            return super()._raw_pixels(rows, cols, sel, idx)
        # read the row span the pixels touch, in blocks of segments
        out = np.empty((rows.size, idx.size), self.dtype)
        order = np.argsort(rows, kind="stable")
        seg_rows = self._segment_rows()
        r_sorted = rows[order]
        starts = (r_sorted // seg_rows) * seg_rows
        for s in np.unique(starts):
            m = order[starts == s]
            block = self._read_segments(int(s), min(int(s) + seg_rows, self.lines), idx)
            out[m] = block[rows[m] - s, cols[m]]
        return out

    def _segment_rows(self) -> int:
        p = self._page
        return int(p.tilelength if p.is_tiled else min(p.rowsperstrip or self.lines, self.lines))

    def _read_segments(self, row0: int, row1: int, idx: np.ndarray) -> np.ndarray:
        """Decode only the strips/tiles covering rows [row0, row1) (and bands idx if planar
        separate); return (rows, samples, nb) in the file dtype."""
        if self._tif is None:
            raise ValueError("the GeoTIFF cube is closed")
        p = self._page
        seg_h = self._segment_rows()
        seg_w = int(p.tilewidth) if p.is_tiled else self.samples
        n_across = math.ceil(self.samples / seg_w)
        n_down = math.ceil(self.lines / seg_h)
        per_plane = n_down * n_across
        ty0, ty1 = row0 // seg_h, (row1 - 1) // seg_h
        planes = idx if self._separate else np.array([0])
        ids = [int(pl) * per_plane + ty * n_across + tx
               for pl in planes for ty in range(ty0, ty1 + 1) for tx in range(n_across)]
        band_col = {int(b): k for k, b in enumerate(planes)}
        top = ty0 * seg_h
        nrows = (ty1 + 1) * seg_h - top
        ncomp = planes.size if self._separate else self.bands
        buf = np.zeros((nrows, n_across * seg_w, ncomp), self.dtype)
        offsets = [p.dataoffsets[i] for i in ids]
        counts = [p.databytecounts[i] for i in ids]
        fh = self._tif.filehandle
        decode = p.decode
        for data, index in fh.read_segments(offsets, counts, indices=ids, sort=True):
            # a strip that does not decode to its declared size is a damaged file
            with library_errors(self.path, "TIFF file", parsing=True):
                seg, (s, _d, h, w, _c), _shape = decode(data, index)
            if seg is None:  # a missing (sparse) segment keeps zeros
                continue
            seg = seg.reshape(seg.shape[-3], seg.shape[-2], seg.shape[-1])  # (h, w, comps)
            rr = slice(h - top, h - top + seg.shape[0])
            cc = slice(w, w + seg.shape[1])
            if self._separate:
                buf[rr, cc, band_col[int(s)]] = seg[..., 0]
            else:
                buf[rr, cc, :] = seg
        out = buf[row0 - top:row1 - top, :self.samples]
        return out if self._separate else out[:, :, idx]

    def close(self) -> None:
        super().close()
        if getattr(self, "_tif", None) is not None:
            self._tif.close()
            self._tif = None


def open_geotiff(path) -> GeoTiffCube:
    """Open a multi-band GeoTIFF lazily as a SpectralCube.

    Raises
    ------
    InputError
        Missing or unreadable file, malformed GDAL metadata, per-band metadata missing for
        some bands, bad georeferencing tags.
    """
    return GeoTiffCube(regular_file(path, "GeoTIFF file"))
