"""The emulated unit through the unmodified pyusb core: descriptors, control requests."""

from __future__ import annotations

import errno
import struct
import subprocess
import sys

import numpy as np
import pytest
import usb.core
import usb.util

import nlosjax.device as dev
from nlosjax.device import _protocol as P


@pytest.mark.parametrize("speed, packet", [("full", 64), ("high", 512), ("super", 1024)])
def test_descriptors_through_pyusb(speed, packet):
    unit = dev.EmulatedTagger(None, speed=speed, serial="SN-42")
    backend = dev.EmulatedBackend(unit)
    d = usb.core.find(idVendor=0x1209, idProduct=0x0001, backend=backend)
    assert d is not None and (d.bus, d.address) == (1, 7)
    assert d.manufacturer == "nlosjax" and d.serial_number == "SN-42"
    assert d.product == "nlosjax emulated time tagger"
    assert d.bcdUSB == (0x0300 if speed == "super" else 0x0200)
    assert d.speed == {"full": 2, "high": 3, "super": 4}[speed]
    cfg = d[0]
    assert cfg.bConfigurationValue == 1 and cfg.wTotalLength == len(
        unit.configuration_descriptor_bytes())
    intf = cfg[(0, 0)]
    assert (intf.bInterfaceClass, intf.bInterfaceSubClass, intf.bInterfaceProtocol) == (
        0xFF, 0x54, 0x01)
    assert usb.util.get_string(d, intf.iInterface) == "open time-tagger protocol v1"
    (ep,) = intf.endpoints()
    assert ep.bEndpointAddress == 0x81 and ep.wMaxPacketSize == packet
    assert usb.util.endpoint_type(ep.bmAttributes) == usb.util.ENDPOINT_TYPE_BULK
    assert usb.util.endpoint_direction(ep.bEndpointAddress) == usb.util.ENDPOINT_IN
    if speed == "super":
        assert list(ep.extra_descriptors)[:2] == [6, 0x30]  # SuperSpeed endpoint companion
    # the same bytes a host reads with GET_DESCRIPTOR
    raw = d.ctrl_transfer(0x80, 6, 0x0100, 0, 18)
    assert bytes(raw) == unit.device_descriptor_bytes()
    assert struct.unpack("<H", bytes(raw)[8:10])[0] == 0x1209
    assert "Bulk IN" in str(d)


def test_no_match_and_several_units():
    a = dev.EmulatedTagger(None, serial="A", address=3)
    b = dev.EmulatedTagger(None, serial="B", address=4)
    backend = dev.EmulatedBackend(a, b)
    assert usb.core.find(idVendor=0x1234, backend=backend) is None
    t = dev.OpenTagger.open(backend=backend, serial="B")
    assert t.device.serial_number == "B" and t.device.address == 4
    with pytest.raises(dev.DeviceError, match="no USB time tagger"):
        dev.OpenTagger.open(backend=backend, serial="C")
    t.close()


def test_control_requests_and_parameters():
    scan = dev.SimulatedScan(np.full((2, 64), 0.5), dwell=100, seed=0)
    unit = dev.EmulatedTagger(scan, resolution=4e-12, sync_period=5e-8)
    t = dev.OpenTagger.open(backend=dev.EmulatedBackend(unit))
    assert t.info.record_format is dev.FORMATS["GenericT3"]
    assert (t.resolution, t.global_resolution, t.packet_size) == (4e-12, 5e-8, 512)
    info = t.configure(binning=2, channels=[0], markers=[1, 3], flush_us=5000)
    assert info.resolution == 16e-12 and t.get_param(P.PARAM_BINNING) == 2
    assert t.get_param(P.PARAM_MARKER_ENABLE) == 0b101
    with pytest.raises(dev.DeviceError, match="rejected vendor request 0x03"):
        t.set_param(0x7F, 1)  # unknown parameter: control stall
    with pytest.raises(dev.DeviceError, match="rejected"):
        t.set_param(P.PARAM_BINNING, 99)
    t.start()
    st = t.status()
    assert st.running and st.records > 0 and st.fifo_level == 4 * st.records
    with pytest.raises(dev.DeviceError, match="rejected"):
        t.configure(binning=1)  # not while running
    t.stop()
    assert not t.status().running
    t.clear()
    assert t.status() == dev.DeviceStatus(0, 0, 0, 0, 0)
    with pytest.raises(usb.core.USBError) as info:
        t.device.ctrl_transfer(0xC0, 0x55, 0, 0, 8)
    assert info.value.errno == errno.EPIPE
    t.close()


def test_interface_claimed_by_another_handle():
    unit = dev.EmulatedTagger(None)
    backend = dev.EmulatedBackend(unit)
    t1 = dev.OpenTagger.open(backend=backend)
    d2 = usb.core.find(backend=backend)  # a second pyusb Device (another handle)
    with pytest.raises(usb.core.USBError) as info:
        usb.util.claim_interface(d2, 0)
    assert info.value.errno == errno.EBUSY
    t1.close()
    usb.util.claim_interface(d2, 0)
    usb.util.dispose_resources(d2)


def test_not_an_open_protocol_unit():
    unit = dev.EmulatedTagger(None)
    unit.info = lambda: None  # a unit whose GET_INFO reply is garbage
    unit._vendor = lambda r, v, d, d2h: b"\x00" * 40
    with pytest.raises(dev.DeviceError, match="not an open-protocol unit"):
        dev.OpenTagger.open(backend=dev.EmulatedBackend(unit))


def test_transfer_size_must_be_a_multiple_of_the_packet_size():
    unit = dev.EmulatedTagger(None)
    t = dev.OpenTagger.open(backend=dev.EmulatedBackend(unit))
    with pytest.raises(ValueError, match="multiple of the endpoint's packet size 512"):
        dev.BulkReader(t.device, t.endpoint, transfer_size=1000)
    with pytest.raises(ValueError, match="multiple"):
        t.stream(transfer_size=3 * 512 + 4)
    assert t.stream(transfer_size=3 * 512).reader.transfer_size == 1536
    t.close()


def test_unplugged_unit_disappears():
    unit = dev.EmulatedTagger(None)
    backend = dev.EmulatedBackend(unit)
    t = dev.OpenTagger.open(backend=backend)
    unit.unplugged = True
    assert usb.core.find(backend=backend) is None
    with pytest.raises(dev.DeviceDisconnectedError):
        t.status()


def test_libusb_lookup():
    pytest.importorskip("libusb_package")
    backend = dev.find_libusb_backend()
    assert backend is not None and hasattr(backend, "enumerate_devices")


def test_import_does_not_import_jax():
    code = ("import nlosjax.device, nlosjax.device.cli, sys; assert 'jax' not in sys.modules, "
            "sorted(m for m in sys.modules if m.startswith('jax'))")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
