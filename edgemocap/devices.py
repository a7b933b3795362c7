"""Find attached depth cameras: USB ids through pyusb, plus DepthAI's own discovery.

The id table is from ecosystem-notes 3.3 (sources: luxonis/XLink, OpenNI2's PS1080 driver,
libfreenect/libfreenect2, Orbbec udev rules, librealsense). Reading descriptor numbers does not
open a device, so listing needs no udev permissions. The USB backend is the libusb that
`libusb_package` bundles when installed, else the system libusb-1.0.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from edgemocap.errors import MissingExtraError, SourceError

log = logging.getLogger(__name__)

NOT_SUPPORTED = "not supported"
NO_BACKEND_MESSAGE = ("no USB backend (pip install 'edgemocap[usb]' or "
                      "apt-get install libusb-1.0-0)")

# (vendor, product) -> (name, the source spec that opens it or why not)
USB_IDS: dict[tuple[int, int], tuple[str, str]] = {
    (0x03E7, 0x2485): ("Luxonis OAK (Myriad X, unbooted)", "depthai"),
    (0x03E7, 0x2150): ("Movidius Myriad 2 (unbooted)", "depthai"),
    (0x03E7, 0xF63B): ("Luxonis OAK (booted)", "depthai"),
    (0x03E7, 0xF63C): ("Luxonis OAK (bootloader)", "depthai"),
    (0x03E7, 0xF63D): ("Luxonis OAK (flash-booted)", "depthai"),
    **{(0x1D27, pid): ("PrimeSense PS1080 (Carmine / Xtion)", "openni")
       for pid in (0x0500, 0x0600, 0x0601, 0x0609)},
    **{(0x1D27, pid): ("PrimeSense device", "openni (if its driver knows it)")
       for pid in (0x0200, 0x0300, 0x0400, 0x0401, 0x1280, 0x2100, 0x2200, 0xF9DB)},
    (0x045E, 0x02AE): ("Kinect v1 (Xbox 360) camera",
                       NOT_SUPPORTED + " (needs libfreenect's OpenNI2 driver)"),
    (0x045E, 0x02AD): ("Kinect v1 audio", NOT_SUPPORTED),
    (0x045E, 0x02B0): ("Kinect v1 motor", NOT_SUPPORTED),
    (0x045E, 0x02BF): ("Kinect for Windows v1 camera",
                       NOT_SUPPORTED + " (needs libfreenect's OpenNI2 driver)"),
    (0x045E, 0x02BE): ("Kinect for Windows v1 audio", NOT_SUPPORTED),
    (0x045E, 0x02C3): ("Kinect for Windows v1 (alt)", NOT_SUPPORTED),
    (0x045E, 0x02BB): ("Kinect for Windows v1 (alt)", NOT_SUPPORTED),
    (0x045E, 0x02C2): ("Microsoft Kinect-family device", NOT_SUPPORTED),
    (0x045E, 0x02D8): ("Kinect v2", NOT_SUPPORTED + " (libfreenect2)"),
    (0x045E, 0x02C4): ("Kinect v2 (preview)", NOT_SUPPORTED + " (libfreenect2)"),
    (0x045E, 0x02D9): ("Kinect v2 camera", NOT_SUPPORTED + " (libfreenect2)"),
    **{(0x2BC5, pid): (name, "openni (with Orbbec's OpenNI2 build)") for pid, name in (
        (0x0401, "Orbbec Astra"), (0x0402, "Orbbec Astra S"), (0x0403, "Orbbec Astra Pro"),
        (0x0404, "Orbbec Astra Mini"), (0x0407, "Orbbec Astra Mini S"))},
    **{(0x2BC5, pid): (name, NOT_SUPPORTED + " (OrbbecSDK)") for pid, name in (
        (0x0635, "Orbbec Femto"), (0x0638, "Orbbec Femto W"), (0x0669, "Orbbec Femto Mega"),
        (0x066B, "Orbbec Femto Bolt"), (0x0670, "Orbbec Gemini 2"),
        (0x0671, "Orbbec Gemini 2 XL"), (0x0673, "Orbbec Gemini 2 L"),
        (0x0675, "Orbbec Gemini 2 VL"), (0x0636, "Orbbec Astra+"), (0x0632, "Orbbec Astra+"),
        (0x0637, "Orbbec Astra+ S"), (0x0633, "Orbbec Astra+ S"), (0x0660, "Orbbec Astra 2"),
        (0x069D, "Orbbec Astra Pro 2"))},
    **{(0x8086, pid): (name, NOT_SUPPORTED + " (librealsense)") for pid, name in (
        (0x0AD1, "Intel RealSense D400"), (0x0AD2, "Intel RealSense D410"),
        (0x0AD3, "Intel RealSense D415"), (0x0AD4, "Intel RealSense D430"),
        (0x0B07, "Intel RealSense D435"), (0x0B3A, "Intel RealSense D435i"),
        (0x0B5B, "Intel RealSense D405"), (0x0B5C, "Intel RealSense D455"),
        (0x0B4D, "Intel RealSense D465"), (0x0AD6, "Intel RealSense D400 (USB2)"),
        (0x0ADB, "Intel RealSense D400 (recovery)"))},
}
# Vendors whose every product is a camera of one family (the OAK's PID changes while booting).
VENDOR_FALLBACK: dict[int, tuple[str, str]] = {
    0x03E7: ("Luxonis / Movidius device", "depthai"),
    0x1D27: ("PrimeSense device", "openni (if its driver knows it)"),
    0x2BC5: ("Orbbec device", NOT_SUPPORTED),
}


@dataclass(frozen=True)
class FoundDevice:
    vendor_id: int | None
    product_id: int | None
    name: str
    source: str
    where: str  # bus/address for USB, the device id for DepthAI
    via: str  # "usb" or "depthai"

    @property
    def usb_id(self) -> str:
        if self.vendor_id is None:
            return "-"
        return f"{self.vendor_id:04x}:{self.product_id:04x}"


def identify(vendor_id: int, product_id: int) -> tuple[str, str] | None:
    """(name, source) of a known depth camera, None for anything else."""
    known = USB_IDS.get((vendor_id, product_id))
    if known is not None:
        return known
    return VENDOR_FALLBACK.get(vendor_id)


def usb_backend():
    """A pyusb libusb1 backend; SourceError when there is none."""
    try:
        import usb.backend.libusb1
    except ImportError:
        raise MissingExtraError("pyusb", "usb", "USB device listing") from None
    backend = None
    try:
        import libusb_package

        backend = libusb_package.get_libusb1_backend()
    except ImportError:
        pass
    except Exception as exc:  # noqa: BLE001 - a broken bundled library: fall back
        log.debug("libusb_package backend failed: %s", exc)
    if backend is None:
        backend = usb.backend.libusb1.get_backend()
    if backend is None:
        raise SourceError(NO_BACKEND_MESSAGE)
    return backend


def list_usb_devices(backend=None) -> list[FoundDevice]:
    """Known depth cameras on the USB buses."""
    import usb.core

    backend = backend or usb_backend()
    try:
        found = list(usb.core.find(find_all=True, backend=backend))
    except usb.core.NoBackendError:
        raise SourceError(NO_BACKEND_MESSAGE) from None
    except usb.core.USBError as exc:
        raise SourceError(f"USB enumeration failed: {exc}") from None
    devices = []
    for dev in found:
        known = identify(dev.idVendor, dev.idProduct)
        if known is None:
            continue
        name, source = known
        devices.append(FoundDevice(dev.idVendor, dev.idProduct, name, source,
                                   f"bus {dev.bus} addr {dev.address}", "usb"))
    return devices


def list_depthai() -> list[FoundDevice]:
    """OAK devices as DepthAI sees them (also PoE ones); [] when depthai is not installed."""
    try:
        from edgemocap.sources.depthai_source import list_depthai_devices

        infos = list_depthai_devices()
    except MissingExtraError:
        return []
    devices = []
    for info in infos:
        device_id = getattr(info, "deviceId", "") or getattr(info, "name", "")
        state = str(getattr(info, "state", "")).replace("XLinkDeviceState.", "")
        devices.append(FoundDevice(None, None, f"Luxonis OAK ({state})", f"depthai:{device_id}",
                                   str(device_id), "depthai"))
    return devices


def format_table(devices: list[FoundDevice]) -> str:
    rows = [("USB ID", "DEVICE", "SOURCE", "WHERE")]
    rows += [(d.usb_id, d.name, d.source, d.where) for d in devices]
    widths = [max(len(row[i]) for row in rows) for i in range(3)]
    return "\n".join(f"{r[0]:<{widths[0]}}  {r[1]:<{widths[1]}}  {r[2]:<{widths[2]}}  {r[3]}"
                     for r in rows)
