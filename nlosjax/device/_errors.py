"""Errors raised by ``nlosjax.device``.

The stream faults (:class:`DeviceDisconnectedError`, :class:`DeviceOverflowError`) are raised
only after every byte received before the fault has been handed to the consumer, so a caller
that catches them still holds everything the unit delivered.
"""

from __future__ import annotations

import errno

__all__ = [
    "DeviceError",
    "CorruptRecordError",
    "TruncatedRecordError",
    "StreamEndedError",
    "DeviceDisconnectedError",
    "DeviceOverflowError",
    "AcquisitionError",
]


class DeviceError(RuntimeError):
    """Base class of the errors of ``nlosjax.device``."""


class CorruptRecordError(DeviceError, ValueError):
    """A record that no valid stream of its format contains.

    Attributes
    ----------
    index : int
        Index of the bad record in the whole stream (0 = first record fed to the decoder).
    offset : int
        Byte offset of the bad record in the whole stream.
    value : int
        The raw 32-bit record.
    reason : str
        What is wrong with it.
    events : Events or None
        The events decoded from the same ``feed`` call before the bad record (nothing of the
        stream before the bad record is lost: earlier calls already returned theirs).
    """

    def __init__(self, message, *, index=-1, offset=-1, value=0, reason="", events=None):
        super().__init__(message)
        self.index = int(index)
        self.offset = int(offset)
        self.value = int(value)
        self.reason = reason
        self.events = events


class TruncatedRecordError(CorruptRecordError):
    """The stream (or file) ended part-way through a record."""


class StreamEndedError(DeviceError, OSError):
    """The record stream ended abnormally; everything received before was delivered.

    Attributes
    ----------
    bytes_received : int
        Bytes delivered to the consumer before the fault.
    """

    def __init__(self, message, *, bytes_received=0, errno_code=None):
        OSError.__init__(self, errno_code, message)
        self.bytes_received = int(bytes_received)

    def __str__(self):
        return str(self.strerror)


class DeviceDisconnectedError(StreamEndedError):
    """The unit went away (unplugged, powered off, reset) while streaming."""

    def __init__(self, message, *, bytes_received=0):
        super().__init__(message, bytes_received=bytes_received, errno_code=errno.ENODEV)


class DeviceOverflowError(StreamEndedError):
    """Data were lost: the unit's FIFO overran, or the USB transfer overflowed (babble)."""

    def __init__(self, message, *, bytes_received=0):
        super().__init__(message, bytes_received=bytes_received, errno_code=errno.EOVERFLOW)


class AcquisitionError(DeviceError):
    """An acquisition ended by a fault; ``result`` holds everything acquired before it.

    Attributes
    ----------
    result : AcquisitionResult
        The partial result (histograms of every photon received before the fault).
    """

    def __init__(self, message, result):
        super().__init__(message)
        self.result = result
