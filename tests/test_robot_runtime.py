"""The robot runtime in a robot's environment: Python 3.11, numpy 1.26, tflite-runtime 2.14, nothing else.

``make test`` builds ``.venv-robot`` (``make robot-venv``); run alone, this test builds it when missing
and otherwise skips with the reason (pytest -rs prints it).  Only the robot's files of the package
(``export/runtime.py`` and the torch-free ``message.py`` it imports) are copied into a temporary
directory, so an import of anything else of the package fails there, and their message bytes for the
exported tiny model must equal the main environment's (ai-edge-litert, numpy 2).
"""

from __future__ import annotations

import ast
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
ROBOT_VENV = ROOT / ".venv-robot"
ROBOT_FILES = {"tasknet_edge/__init__.py": ROOT / "tasknet_edge" / "__init__.py",
               "tasknet_edge/message.py": ROOT / "tasknet_edge" / "message.py",
               "tasknet_edge/export/__init__.py": ROOT / "export" / "__init__.py",
               "tasknet_edge/export/runtime.py": ROOT / "export" / "runtime.py"}

ROBOT_SCRIPT = r"""
import json, sys
sys.path.insert(0, sys.argv[1])  # the directory holding only the robot's files of the package
import numpy as np
from tasknet_edge.export import runtime
enc = runtime.RobotEncoder(sys.argv[2])
with open(sys.argv[4], "wb") as f:
    for name in ("nchw_float", "nhwc_uint8"):
        for frame in np.load(sys.argv[3])[name]:
            f.write(enc.encode(frame))
heavy = ("torch", "tensorflow", "onnx", "onnxruntime", "ai_edge_litert")
print(json.dumps({"interpreter": runtime.interpreter_name(), "numpy": np.__version__,
                  "python": list(sys.version_info[:2]),
                  "heavy_modules": sorted(m for m in sys.modules if m.split(".")[0] in heavy)}))
"""


def _robot_python() -> Path:
    py = ROBOT_VENV / "bin" / "python"
    if (ROBOT_VENV / ".installed").is_file() and py.exists():
        return py
    if shutil.which("make") is None:
        pytest.skip(".venv-robot is missing and 'make' is not installed to build it (make robot-venv)")
    res = subprocess.run(["make", "-C", str(ROOT), "robot-venv"], capture_output=True, text=True, timeout=600)
    if res.returncode != 0 or not py.exists():
        tail = (res.stderr or res.stdout).strip().splitlines()[-1:] or ["no output"]
        pytest.skip(f".venv-robot is missing and 'make robot-venv' failed (PyPI unreachable?): {tail[0][:200]}")
    return py


def test_runtime_imports_only_numpy_and_a_tflite_interpreter():
    """Statically: module-level imports are stdlib + numpy; interpreters and onnxruntime load lazily."""
    for name in ("tasknet_edge/message.py", "tasknet_edge/export/runtime.py"):
        tree = ast.parse(ROBOT_FILES[name].read_text())
        top: set[str] = set()
        for node in tree.body:
            if isinstance(node, ast.Import):
                top |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                top.add(node.module or "")
        assert top <= {"__future__", "os", "sys", "typing", "numpy", "tasknet_edge"}, (name, top)
    inner = {(n.module or "").split(".")[0] if isinstance(n, ast.ImportFrom) else n.names[0].name.split(".")[0]
             for n in ast.walk(tree) if isinstance(n, ast.Import | ast.ImportFrom)} - top
    assert inner <= {"tflite_runtime", "ai_edge_litert", "onnxruntime"}, inner


def test_robot_venv_gives_the_same_bytes(tmp_path_factory, tmp_path):
    from tasknet_edge.export.runtime import RobotEncoder

    from tasknet_edge.samples import cached_tiny_export

    py = _robot_python()
    tiny = cached_tiny_export(tmp_path_factory.getbasetemp() / "tiny_export_cache")
    model = tiny["out_dir"] / "robot.tflite"
    x = tiny["data"]["test"][0][:48]
    frames = {"nchw_float": x, "nhwc_uint8": np.rint(np.transpose(x[:8], (0, 2, 3, 1)) * 255).astype(np.uint8)}
    np.savez(tmp_path / "frames.npz", **frames)
    lib = tmp_path / "robot_lib"
    for rel, src in ROBOT_FILES.items():
        (lib / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(src, lib / rel)
    (tmp_path / "robot.py").write_text(ROBOT_SCRIPT)
    res = subprocess.run([str(py), "-I", str(tmp_path / "robot.py"), str(lib), str(model),
                          str(tmp_path / "frames.npz"), str(tmp_path / "robot.bin")],
                         capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    info = json.loads(res.stdout.strip().splitlines()[-1])
    assert info["interpreter"] == "tflite_runtime" and info["numpy"] == "1.26.4" and info["python"] == [3, 11]
    assert info["heavy_modules"] == []

    enc = RobotEncoder(model)  # main environment: ai-edge-litert, numpy 2
    main = b"".join(enc.encode(f) for name in ("nchw_float", "nhwc_uint8") for f in frames[name])
    robot = (tmp_path / "robot.bin").read_bytes()
    assert len(robot) == len(main) == 56 * 8
    assert robot == main
    assert sys.version_info[:2] == (3, 11)
