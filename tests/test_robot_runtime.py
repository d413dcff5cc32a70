"""The robot runtime in a robot's environment: Python 3.11, numpy 1.26, tflite-runtime 2.14, Zenoh, nothing else.

``make test`` builds ``.venv-robot`` (``make robot-venv``); run alone, this test builds it when missing
and otherwise skips with the reason (pytest -rs prints it).  Only the robot's files of the package
(``export/runtime.py`` and the torch-free ``message.py`` it imports) are copied into a temporary
directory, so an import of anything else of the package fails there, and their message bytes for the
exported tiny model must equal the main environment's (ai-edge-litert, numpy 2).  The same way, the
robot's end of the link (``python -m tasknet_edge.link.robot``) runs there against a server in the main
environment.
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
               "tasknet_edge/codec/__init__.py": ROOT / "tasknet_edge" / "codec" / "__init__.py",
               "tasknet_edge/codec/message.py": ROOT / "tasknet_edge" / "codec" / "message.py",
               "tasknet_edge/export/__init__.py": ROOT / "export" / "__init__.py",
               "tasknet_edge/export/runtime.py": ROOT / "export" / "runtime.py"}
ROBOT_LINK_FILES = {**ROBOT_FILES,
                    "tasknet_edge/errors.py": ROOT / "tasknet_edge" / "errors.py",
                    "tasknet_edge/data/__init__.py": ROOT / "tasknet_edge" / "data" / "__init__.py",
                    "tasknet_edge/data/input_files.py": ROOT / "tasknet_edge" / "data" / "input_files.py",
                    "tasknet_edge/store/__init__.py": ROOT / "tasknet_edge" / "store" / "__init__.py",
                    "tasknet_edge/store/artifacts.py": ROOT / "tasknet_edge" / "store" / "artifacts.py",
                    **{f"tasknet_edge/link/{m}.py": ROOT / "tasknet_edge" / "link" / f"{m}.py"
                       for m in ("__init__", "frame", "deploy", "transport", "emulator", "client", "robot")}}
HEAVY = ("torch", "tensorflow", "onnx", "onnxruntime", "ai_edge_litert", "click")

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


LINK_SCRIPT = r"""
import json, runpy, sys
sys.path.insert(0, sys.argv[1])  # only the robot's files of the package
sys.argv = ["tasknet robot", *sys.argv[2:]]
code = 0
try:
    runpy.run_module("tasknet_edge.link.robot", run_name="__main__")
except SystemExit as e:
    code = e.code
print(json.dumps({"code": code, "heavy_modules": sorted(m for m in sys.modules if m.split(".")[0] in HEAVY_NAMES),
                  "zenoh": "zenoh" in sys.modules, "numpy": __import__("numpy").__version__}))
""".replace("HEAVY_NAMES", repr(HEAVY))


def _copy_robot_files(files: dict[str, Path], lib: Path) -> Path:
    for rel, src in files.items():
        (lib / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(src, lib / rel)
    return lib


def _robot_python() -> Path:
    py = ROBOT_VENV / "bin" / "python"
    if (ROBOT_VENV / ".installed").is_file() and py.exists():
        return py
    if shutil.which("make") is None:
        pytest.skip(".venv-robot is missing and 'make' is not installed to build it (make robot-venv)")
    res = subprocess.run(["make", "-C", str(ROOT), "robot-venv"], capture_output=True, text=True, timeout=600)
    if res.returncode != 0:
        # the cause as make and the installer gave it: the last line that names an error, else the last line
        lines = [ln.strip() for ln in (res.stderr + "\n" + res.stdout).splitlines() if ln.strip()]
        cause = next((ln for ln in reversed(lines) if "error" in ln.lower() or "needs" in ln), None)
        pytest.skip(f".venv-robot is missing and 'make robot-venv' failed (exit {res.returncode}): "
                    f"{(cause or (lines[-1] if lines else 'no output'))[:300]}")
    if not py.exists():
        pytest.skip(f"'make robot-venv' succeeded but left no {py}")
    return py


def _from(node: ast.ImportFrom) -> str:
    """The top-level package a ``from ... import`` reads (relative imports stay in tasknet_edge)."""
    return "tasknet_edge" if node.level else (node.module or "").split(".")[0]


def _imports(path: Path) -> tuple[set[str], set[str]]:
    """(top-level names imported at module level, those imported anywhere else)."""
    tree = ast.parse(path.read_text())
    top: set[str] = set()
    for node in tree.body:
        if isinstance(node, ast.Import):
            top |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            top.add(_from(node))
    every = {_from(n) if isinstance(n, ast.ImportFrom) else a.name.split(".")[0]
             for n in ast.walk(tree) if isinstance(n, ast.Import | ast.ImportFrom)
             for a in (n.names if isinstance(n, ast.Import) else n.names[:1])}
    return top, every - top


def test_runtime_imports_only_numpy_and_a_tflite_interpreter():
    """Statically: module-level imports are stdlib + numpy; interpreters, onnxruntime and the entropy coder
    (constriction) load lazily.  The message kinds' torch side (training and export) imports torch inside
    the methods the robot never calls; the robot-venv tests below show that nothing heavy is loaded."""
    for name in ("tasknet_edge/codec/message.py", "tasknet_edge/export/runtime.py"):
        top, inner = _imports(ROBOT_FILES[name])
        assert top <= {"__future__", "os", "sys", "typing", "numpy", "tasknet_edge"}, (name, top)
        lazy = {"tflite_runtime", "ai_edge_litert", "onnxruntime", "constriction", "json", "numpy"}
        assert inner <= lazy | ({"torch"} if name.endswith("message.py") else set()), inner


def test_robot_link_modules_import_only_stdlib_numpy_and_zenoh():
    """The robot's end of the link: stdlib and numpy at module level (message.py imports numpy lazily); zenoh, a TFLite interpreter and
    Pillow (image folders) and (the training environment's) recipes only inside functions; never torch,
    TensorFlow, ONNX or click."""
    for name, path in ROBOT_LINK_FILES.items():
        top, inner = _imports(path)
        assert not top & set(HEAVY) and top - set(sys.stdlib_module_names) <= {"numpy", "tasknet_edge"}, (name, top)
        lazy = {"numpy", "zenoh", "tflite_runtime", "ai_edge_litert", "onnxruntime", "PIL", "tasknet_edge",
                "constriction"}
        if name in ("tasknet_edge/store/artifacts.py", "tasknet_edge/codec/message.py"):  # their training-only
            lazy.add("torch")  # helpers (checkpoints; the message kinds' torch side) load torch when called
        assert inner - set(sys.stdlib_module_names) <= lazy, (name, inner)


def test_robot_venv_gives_the_same_bytes(tiny_export, tmp_path):
    from tasknet_edge.export.runtime import RobotEncoder

    py = _robot_python()
    model = tiny_export["out_dir"] / "robot.tflite"
    x = tiny_export["data"]["test"][0][:48]
    frames = {"nchw_float": x, "nhwc_uint8": np.rint(np.transpose(x[:8], (0, 2, 3, 1)) * 255).astype(np.uint8)}
    np.savez(tmp_path / "frames.npz", **frames)
    lib = _copy_robot_files(ROBOT_FILES, tmp_path / "robot_lib")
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


CODED_SCRIPT = r"""
import json, sys
sys.path.insert(0, sys.argv[1])  # only the robot's files of the package
import numpy as np
from tasknet_edge.export import runtime
enc = runtime.RobotEncoder(sys.argv[2] + "/robot.tflite")
table = runtime.read_prior(sys.argv[2] + "/prior.json", enc.message_size)
x = np.load(sys.argv[3])["x"]
sizes = [int(s) for s in sys.argv[5].split(",")]
blocks, at = [], 0
for n in sizes:
    blocks.append(enc.encode_block(x[at:at + n], table).hex())
    at += n
heavy = ("torch", "tensorflow", "onnx", "onnxruntime", "ai_edge_litert")
json.dump({"blocks": blocks, "numpy": np.__version__, "constriction": __import__("constriction").__name__,
           "heavy_modules": sorted(m for m in sys.modules if m.split(".")[0] in heavy)}, open(sys.argv[4], "w"))
"""


def test_entropy_coded_blocks_from_the_robot_venv_decode_exactly_on_the_server(tiny_export, tmp_path):
    """Entropy-coded payloads across the two environments: the robot venv (numpy 1.26, tflite-runtime,
    constriction) codes blocks of 1..64 messages of the exported tiny pair under its prior.json; the
    server's decoder here (numpy 2, onnxruntime) must get back exactly the messages this environment's
    encoder sends, and the same task outputs."""
    from tasknet_edge.export.runtime import RobotEncoder, ServerDecoder
    from tasknet_edge.export.verify import load_prior

    from tasknet_edge.codec import message as msg

    py = _robot_python()
    export = tiny_export["out_dir"]
    x = tiny_export["data"]["test"][0][:120]
    np.savez(tmp_path / "inputs.npz", x=x)
    sizes = [1, 2, 3, 7, 8, 35, 64]
    lib = _copy_robot_files(ROBOT_FILES, tmp_path / "robot_lib")
    (tmp_path / "coded.py").write_text(CODED_SCRIPT)
    res = subprocess.run([str(py), "-I", str(tmp_path / "coded.py"), str(lib), str(export), str(tmp_path / "inputs.npz"),
                          str(tmp_path / "out.json"), ",".join(map(str, sizes))],
                         capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads((tmp_path / "out.json").read_text())
    assert out["numpy"] == "1.26.4" and out["heavy_modules"] == []
    table = load_prior(export)
    enc, dec = RobotEncoder(export / "robot.tflite"), ServerDecoder(export / "server.onnx")
    want = enc.encode_many(x[:sum(sizes)])
    at = 0
    for n, block in zip(sizes, out["blocks"], strict=True):
        data = bytes.fromhex(block)
        assert data == msg.code_block(want[at:at + n], table)  # the same bytes from both coders
        assert np.array_equal(msg.decode_block(data, n, table), want[at:at + n])
        np.testing.assert_array_equal(dec.decode_block(data, n, table), dec.decode_many(want[at:at + n]))
        at += n


def test_tasknet_robot_runs_in_the_robot_venv(tiny_export, tmp_path):
    """``tasknet robot``'s program in the robot venv (tflite-runtime, numpy 1.26, zenoh; only the robot's
    files of the package) against ``tasknet serve`` in this one, over tcp/127.0.0.1: every input
    answered, the accuracy the deployed pair has offline, and no heavy module imported."""
    from tasknet_edge.export.runtime import RobotEncoder, ServerDecoder

    from tasknet_edge.link.bench import ServerProcess, free_port

    py = _robot_python()
    export = tiny_export["out_dir"]
    x, y = tiny_export["data"]["test"][0][:48], tiny_export["data"]["test"][1][:48]
    np.savez(tmp_path / "inputs.npz", x=x, y=y)
    lib = _copy_robot_files(ROBOT_LINK_FILES, tmp_path / "robot_lib")
    (tmp_path / "robot.py").write_text(LINK_SCRIPT)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    server = ServerProcess(export, endpoint, tmp_path / "server.json", lifetime_s=120)
    server.start()  # returns once it serves
    try:
        res = subprocess.run([str(py), "-I", str(tmp_path / "robot.py"), str(lib), str(export), "--data",
                              str(tmp_path / "inputs.npz"), "--connect", endpoint, "--timeout", "60", "--out",
                              str(tmp_path / "report.json")], capture_output=True, text=True, timeout=180, cwd=tmp_path)
    finally:
        served = server.stop()
    assert res.returncode == 0, res.stderr[-2000:] + "\n".join(list(server.lines)[-5:])
    assert served["messages"] == 48 and served["errors"] == {}
    info = json.loads(res.stdout.strip().splitlines()[-1])
    assert info["code"] in (0, None) and info["heavy_modules"] == [] and info["zenoh"] and info["numpy"] == "1.26.4"
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["interpreter"] == "tflite_runtime" and report["answered"] == 48 and report["uplink"]["resent"] == 0
    offline = ServerDecoder(export / "server.onnx").decode_many(RobotEncoder(export / "robot.tflite").encode_many(x))
    assert report["accuracy"] == float(np.mean(offline.argmax(1) == y))
