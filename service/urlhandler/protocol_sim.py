"""``sim://<segment>?motion=walk&rate=100&...``: a simulated ISP as a pyserial port.

The port is the read end of a pipe that the simulator hub fills at real-time pace, so it has a real
file descriptor and works with ``selectors`` like any serial device. Options: see docs/simulator.md.
"""

from __future__ import annotations

import fcntl
import os
import struct
import termios
import time

import serial
from serial.serialutil import PortNotOpenError, SerialBase, SerialException

from service import simhub


class Serial(SerialBase):
    def open(self):
        if self._port is None:
            raise SerialException("port must be configured before it can be used")
        if self.is_open:
            raise SerialException("port already open")
        try:
            segment, opts = simhub.parse_url(self._port)
        except ValueError as e:
            raise SerialException(str(e)) from None
        if opts.unreachable_s > 0:
            time.sleep(opts.unreachable_s)
            raise SerialException(f"could not open port {self._port}: timed out (simulated unreachable host)")
        hub = simhub.Hub.get()
        if hub.unplugged(segment, opts):
            raise SerialException(f"could not open port {self._port}: simulated unplug")
        r, w = os.pipe()
        os.set_blocking(r, False)
        os.set_blocking(w, False)
        try:
            fcntl.fcntl(w, 1031, 1 << 20)   # F_SETPIPE_SZ: room for bursts
        except OSError:
            pass
        self._r = r
        self._stream = hub.add(segment, opts, w)
        self.is_open = True

    def close(self):
        if self.is_open:
            simhub.Hub.get().remove(self._stream)
            for fd in (self._r, self._stream.fd):
                try:
                    os.close(fd)
                except OSError:
                    pass
            self.is_open = False

    def fileno(self):
        if not self.is_open:
            raise PortNotOpenError()
        return self._r

    @property
    def in_waiting(self):
        buf = fcntl.ioctl(self._r, termios.FIONREAD, struct.pack("I", 0))
        return struct.unpack("I", buf)[0]

    def read(self, size=1):
        if not self.is_open:
            raise PortNotOpenError()
        try:
            data = os.read(self._r, size)
        except BlockingIOError:
            return b""
        if not data:
            raise SerialException("simulated ISP disconnected")
        return data

    def write(self, data):
        raise SerialException("ISPs are read-only in protocol version 1")

    def _reconfigure_port(self, *args, **kwargs):
        pass

    def reset_input_buffer(self):
        pass

    def reset_output_buffer(self):
        pass


__all__ = ["Serial", "serial"]
