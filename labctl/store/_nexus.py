"""NeXus groups for viewers and validators: instrument, sample and frame thumbnails.

Every avalanche entry (``/avalanche_NN``, NXentry) gets, at ``begin_avalanche`` like the
rest of its structure:

* ``instrument`` (NXinstrument): ``stage`` (NXpositioner: name, description, soft limits
  in degrees from the lab file, ``value`` = the stage log's positions, hard-linked) and
  ``camera`` (NXdetector: description, serial number, type), each with its identity as an
  NXfabrication (vendor, model, serial number) and every field the device reported as an
  attribute of ``identity`` (NXcollection);
* ``sample`` (NXsample): the batch from the protocol (name, description, temperature in K,
  bead density in kg/m³) and the bead, fluid and drum numbers as further fields;
* ``preview`` (NXdata): one small grey thumbnail per frame (64 × 96 px, from the decoded
  frame the engine measured, or decoded here from the JPEG), ``data`` (n, H, W) uint8 with
  the HDF5 image attributes (``CLASS="IMAGE"``), so that h5web, silx and HDFView show the
  frames as images (the camera's JPEG bytes in ``frames/data`` stay the record).

Nothing here is needed to read θ; a protocol text that is not TOML leaves the sample with
its name only.
"""

from __future__ import annotations

import io
import tomllib
from collections.abc import Mapping
from typing import Any

import h5py
import numpy as np
from numpy.typing import NDArray

THUMB_HEIGHT_PX = 64
THUMB_WIDTH_PX = 96
"""Thumbnail box (3:2 like the D7100's sensor); frames of another aspect are letterboxed."""
THUMB_BYTES = THUMB_HEIGHT_PX * THUMB_WIDTH_PX
THUMB_FRAMES_PER_CHUNK = 32
"""32 thumbnails (192 KiB) per chunk: the chunk a record rewrites stays small (no
measurable cost per record), and 256 chunks per index node hold 8,192 frames per avalanche
before this index would split (decision 0001; the protocols record a few hundred)."""

_STR_FIELDS = {"model": "model", "serial": "serial_number"}


def _vendor(model: str) -> str:
    for vendor in ("PI", "Nikon"):
        if model.startswith(vendor) or vendor.lower() in model.lower().split():
            return vendor
    return ""


def _fabrication(parent: Any, identity: Mapping[str, Any]) -> None:
    fab = parent.create_group("fabrication")
    fab.attrs["NX_class"] = "NXfabrication"
    model = str(identity.get("model", ""))
    vendor = _vendor(model)
    if vendor:
        fab["vendor"] = vendor
    for key, name in _STR_FIELDS.items():
        if identity.get(key):
            fab[name] = str(identity[key])


def _identity(parent: Any, identity: Mapping[str, Any]) -> None:
    """The device's identity: NXfabrication, and every reported field as an attribute of
    ``identity`` (NXcollection)."""
    _fabrication(parent, identity)
    coll = parent.create_group("identity")
    coll.attrs["NX_class"] = "NXcollection"
    for k, v in identity.items():
        coll.attrs[str(k)] = str(v)


def _describe(identity: Mapping[str, Any]) -> str:
    parts = [str(identity[k]) for k in ("model", "stage", "firmware") if identity.get(k)]
    return ", ".join(parts)


def _lab_stage(provenance: Mapping[str, Any]) -> dict[str, Any]:
    try:
        lab = tomllib.loads(str(provenance.get("lab_file_text") or ""))
    except tomllib.TOMLDecodeError:
        return {}
    stage = lab.get("stage", {})
    return stage if isinstance(stage, dict) else {}


def write_instrument(entry: Any, provenance: Mapping[str, Any], stage_group: Any) -> None:
    """``entry/instrument`` with ``stage`` and ``camera`` (see the module docstring)."""
    inst = entry.create_group("instrument")
    inst.attrs["NX_class"] = "NXinstrument"
    inst["name"] = "micro-drum tilt rig"

    stage_id = provenance.get("stage") or {}
    st = inst.create_group("stage")
    st.attrs["NX_class"] = "NXpositioner"
    st["name"] = "rotation_stage"
    st["description"] = _describe(stage_id) or "rotation stage"
    lab_stage = _lab_stage(provenance)
    for field, key in (("soft_limit_min", "min_deg"), ("soft_limit_max", "max_deg")):
        value = lab_stage.get(key)
        if isinstance(value, int | float) and not isinstance(value, bool):
            st[field] = float(value)
            st[field].attrs["units"] = "deg"
    st["value"] = stage_group["position_deg"]
    _identity(st, stage_id)

    camera_id = provenance.get("camera") or {}
    cam = inst.create_group("camera")
    cam.attrs["NX_class"] = "NXdetector"
    cam["description"] = _describe(camera_id) or "camera"
    cam["type"] = "CMOS camera"
    if camera_id.get("serial"):
        cam["serial_number"] = str(camera_id["serial"])
    _identity(cam, camera_id)


_SAMPLE_FIELDS = (
    # (protocol section, key, field name, units)
    ("batch", "diameter_um", "bead_diameter", "um"),
    ("batch", "diameter_sd_um", "bead_diameter_sd", "um"),
    ("batch", "fluid_density_kg_m3", "fluid_density", "kg/m^3"),
    ("batch", "viscosity_pa_s", "fluid_viscosity", "Pa s"),
    ("batch", "salt_mol_l", "salt_concentration", "mol/L"),
    ("drum", "diameter_um", "drum_diameter", "um"),
    ("drum", "width_um", "drum_width", "um"),
    ("drum", "fill_fraction", "fill_fraction", ""),
)


def write_sample(entry: Any, protocol_text: str) -> None:
    """``entry/sample`` (NXsample) from the protocol's ``[batch]`` and ``[drum]``."""
    try:
        proto = tomllib.loads(protocol_text)
    except tomllib.TOMLDecodeError:
        proto = {}
    batch = proto.get("batch", {}) if isinstance(proto.get("batch"), dict) else {}
    sample = entry.create_group("sample")
    sample.attrs["NX_class"] = "NXsample"
    sample["name"] = str(batch.get("name", "unnamed batch"))
    material, fluid = batch.get("material"), batch.get("fluid")
    if material or fluid:
        sample["description"] = f"{material or 'beads'} beads in {fluid or 'fluid'}"
    for key, field, units in (
        ("temperature_k", "temperature", "K"),
        ("density_kg_m3", "density", "kg/m^3"),
    ):
        value = batch.get(key)
        if isinstance(value, int | float) and not isinstance(value, bool):
            sample[field] = float(value)
            sample[field].attrs["units"] = units
    for section, key, field, units in _SAMPLE_FIELDS:
        table = proto.get(section)
        value = table.get(key) if isinstance(table, dict) else None
        if isinstance(value, int | float) and not isinstance(value, bool):
            sample[field] = float(value)
            if units:
                sample[field].attrs["units"] = units


_IMAGE_SIGNATURES = (b"\xff\xd8", b"\x89PNG")


def frame_thumbnail(pixels: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """A grey thumbnail of a decoded frame ((H, W) uint8, as the estimator sees it),
    box-averaged and letterboxed into the thumbnail box (black where it does not reach).
    About 2 ms for a 2000 × 1333 frame, 18 ms for the D7100's 6000 × 4000."""
    from PIL import Image

    img = Image.fromarray(np.ascontiguousarray(pixels, dtype=np.uint8))
    img.thumbnail((THUMB_WIDTH_PX, THUMB_HEIGHT_PX), Image.Resampling.BOX, reducing_gap=2.0)
    small = np.asarray(img, dtype=np.uint8)
    box = np.zeros((THUMB_HEIGHT_PX, THUMB_WIDTH_PX), dtype=np.uint8)
    h, w = small.shape[:2]
    top, left = (THUMB_HEIGHT_PX - h) // 2, (THUMB_WIDTH_PX - w) // 2
    box[top : top + h, left : left + w] = small
    return box


def thumbnail(raw: bytes) -> NDArray[np.uint8]:
    """The thumbnail of a camera file (JPEG or PNG bytes); all black for anything else or
    for bytes that do not decode (a preview never stops a recording). JPEG frames are
    decoded at reduced scale by the decoder itself (DCT scaling)."""
    from PIL import Image

    if not raw.startswith(_IMAGE_SIGNATURES):
        return np.zeros((THUMB_HEIGHT_PX, THUMB_WIDTH_PX), dtype=np.uint8)
    try:
        with Image.open(io.BytesIO(raw)) as img:
            img.draft("L", (THUMB_WIDTH_PX, THUMB_HEIGHT_PX))
            grey = np.asarray(img.convert("L"), dtype=np.uint8)
    except Exception:  # a preview never stops a recording
        return np.zeros((THUMB_HEIGHT_PX, THUMB_WIDTH_PX), dtype=np.uint8)
    return frame_thumbnail(grey)


def create_preview(entry: Any, time_s: Any) -> Any:
    """``entry/preview`` (NXdata, image stack) with an empty growing thumbnail dataset;
    returns the dataset."""
    pv = entry.create_group("preview")
    pv.attrs["NX_class"] = "NXdata"
    pv.attrs["signal"] = "data"
    pv.attrs["axes"] = np.array(["time_s", ".", "."], dtype=h5py.string_dtype())
    pv.attrs["time_s_indices"] = np.int64(0)
    pv.attrs["title"] = "frames (grey thumbnails)"
    data = pv.create_dataset(
        "data",
        shape=(0, THUMB_HEIGHT_PX, THUMB_WIDTH_PX),
        maxshape=(None, THUMB_HEIGHT_PX, THUMB_WIDTH_PX),
        chunks=(THUMB_FRAMES_PER_CHUNK, THUMB_HEIGHT_PX, THUMB_WIDTH_PX),
        dtype=np.uint8,
        fillvalue=0,
    )
    pv["time_s"] = time_s
    data.dims[0].attach_scale(time_s)  # before CLASS: the HDF5 DS API reads that attribute
    data.attrs["interpretation"] = "image"
    data.attrs["long_name"] = "frame thumbnail (grey)"
    # HDF5 image specification: HDFView and h5web offer an image view.
    data.attrs["CLASS"] = np.bytes_("IMAGE")
    data.attrs["IMAGE_SUBCLASS"] = np.bytes_("IMAGE_GRAYSCALE")
    data.attrs["IMAGE_VERSION"] = np.bytes_("1.2")
    data.attrs["IMAGE_WHITE_IS_ZERO"] = np.uint8(0)
    return data
