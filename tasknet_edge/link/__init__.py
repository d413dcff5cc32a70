"""The link between a robot and its server: frame format, Zenoh transport, delivery, emulation.

Everything here except :mod:`~tasknet_edge.link.bench` runs without torch, TensorFlow, ONNX or click
(``server`` imports onnxruntime when it serves), so the robot's side runs in the robot venv.
"""

from __future__ import annotations

import argparse
import sys
from typing import NoReturn


class ArgParser(argparse.ArgumentParser):
    """argparse that reports a bad option as one ``error:`` line and exit code 2, like the ``tasknet`` CLI."""

    def error(self, message: str) -> NoReturn:
        print(f"error: {message} (see {self.prog} --help)", file=sys.stderr)
        sys.exit(2)
