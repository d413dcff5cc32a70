"""SYNTHETIC environmental sensor logs (the paper's Section IV-D), and the compact 1-D CNN that classifies
their windows.

No recordings of the paper's sensor node ship anywhere, so this simulator stands in for them; everything
it makes is labelled synthetic.  A node logs light (lux), temperature (deg C), barometric pressure (hPa)
and relative humidity (%RH) every ``PERIOD_S`` seconds.  The background is physical: a diurnal cycle
(daylight as a clipped sine with passing clouds, temperature lagging the sun by about two hours, humidity
falling as temperature rises), slow weather drift of pressure (a random walk), per-node offsets and sensor
drift, white noise, and each sensor's ADC quantisation.  Each window of ``window`` samples is one of three
classes, with its event's start, duration and strength drawn at random:

* ``tampering`` -- the node is handled or clamped: a hand shades and uncovers the light sensor (fast,
  large light fluctuation), breath and skin raise humidity with fast jitter, temperature creeps up.
* ``heat-spike`` -- a hot-air source (a hair-dryer): temperature rises within seconds by 4-20 deg C and
  decays exponentially; relative humidity drops as the air heats; light is unaffected.
* ``normal`` -- the background alone, including its confounders: clouds (light changes, slower and without
  humidity jitter) and sun on the enclosure (a slow warming of 0.5-2 deg C).

The logs are written as CSV (one file per node, ``train/``, ``valid/`` and ``test/`` folders with disjoint
nodes) and read back by the same CSV loader a user's real logs go through.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

from tasknet_edge.store.artifacts import atomic_dir, write_json

SIMULATOR_VERSION = 1
PERIOD_S = 5.0
CLASSES = ("normal", "tampering", "heat-spike")
COLUMNS = ("light_lux", "temperature_c", "pressure_hpa", "humidity_pct")
# ADC steps: a 16-bit light sensor over 0..65535 lux at 1 lux, SHT3x-like 0.01 deg C and 0.01 %RH, and a
# BMP280-like 0.01 hPa.
QUANTUM = {"light_lux": 1.0, "temperature_c": 0.01, "pressure_hpa": 0.01, "humidity_pct": 0.01}
NODES = {"train": 24, "valid": 6, "test": 6}
WINDOWS_PER_NODE = {"train": 250, "valid": 250, "test": 250}
SPLIT_SEEDS = {"train": 0, "valid": 100_000, "test": 200_000}


def _background(n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """n samples of one node's quiet environment."""
    t = np.arange(n) * PERIOD_S
    day = 86_400.0
    phase = rng.uniform(0, day)
    sun = np.sin(2 * np.pi * (t + phase) / day)
    indoor = rng.random() < 0.3
    peak = rng.uniform(150, 800) if indoor else rng.uniform(5_000, 40_000)
    # clouds: a slowly varying transmission in [0.3, 1] (an Ornstein-Uhlenbeck process, ~10 min memory)
    cloud = np.empty(n)
    c = rng.uniform(0.5, 1.0)
    a = np.exp(-PERIOD_S / 600.0)
    for i in range(n):
        c = a * c + (1 - a) * 0.75 + rng.normal(0, 0.04)
        cloud[i] = c
    light = peak * np.clip(sun, 0, None) * np.clip(cloud, 0.3, 1.0) + rng.uniform(0, 5)
    lag = 2 * 3600.0
    t_mean = rng.uniform(5, 28)
    temp = t_mean + rng.uniform(2, 7) * np.sin(2 * np.pi * (t + phase - lag) / day) \
        + np.cumsum(rng.normal(0, 0.004, n))
    pressure = rng.uniform(985, 1030) + np.cumsum(rng.normal(0, 0.01, n))
    rh0 = rng.uniform(30, 75)
    humidity = rh0 - 2.5 * (temp - t_mean) + np.cumsum(rng.normal(0, 0.01, n))
    return {"light_lux": light, "temperature_c": temp, "pressure_hpa": pressure, "humidity_pct": humidity}


def _event(kind: str, w: int, bg: dict[str, np.ndarray], s: slice, rng: np.random.Generator) -> None:
    """Add one event of ``kind`` to the window ``s`` of the background ``bg`` (in place)."""
    start = rng.integers(0, w // 3)
    dur = int(rng.integers(w // 3, w - start + 1))
    k = np.arange(w)
    on = (k >= start) & (k < start + dur)
    light, temp = bg["light_lux"][s], bg["temperature_c"][s]
    hum = bg["humidity_pct"][s]
    if kind == "tampering":
        # shading: the light falls to 2-40% and back in fast, irregular steps
        shade = np.where(rng.random(w) < rng.uniform(0.3, 0.7), rng.uniform(0.02, 0.4, w), 1.0)
        light *= np.where(on, shade, 1.0)
        light += np.where(on, rng.uniform(0, 30) * rng.random(w), 0.0)  # a torch or a reflection
        jitter = rng.uniform(1.0, 6.0) * rng.standard_normal(w)
        rise = rng.uniform(3, 15) * (1 - np.exp(-np.maximum(k - start, 0) / rng.uniform(2, 6)))
        hum += np.where(on, rise + jitter, 0.0)
        temp += np.where(on, rng.uniform(0.1, 0.8) * (k - start) / max(dur, 1), 0.0)
    elif kind == "heat-spike":
        amp = rng.uniform(4, 20)
        rise = 1 - np.exp(-np.maximum(k - start, 0) / rng.uniform(1, 3))
        decay = np.exp(-np.maximum(k - start - dur, 0) / rng.uniform(5, 20))
        dt = amp * np.where(k >= start, rise * np.where(k >= start + dur, decay, 1.0), 0.0)
        temp += dt
        hum -= np.minimum(hum - 5, hum * (1 - 1 / (1 + 0.06 * dt)))  # RH falls ~6% of itself per deg C
    else:  # normal: its confounders, sometimes
        if rng.random() < 0.4:  # a cloud edge: a single slow step of light
            step = rng.uniform(0.4, 1.6)
            light *= np.where(k >= start, step, 1.0)
        if rng.random() < 0.3:  # sun on the enclosure: slow warming
            temp += rng.uniform(0.5, 2.0) * np.clip((k - start) / max(dur, 1), 0, 1)


def simulate_node(n_windows: int, window: int, seed: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """One node's log: ``n_windows`` consecutive windows of ``window`` samples, each with a random class."""
    rng = np.random.default_rng(seed)
    n = n_windows * window
    bg = _background(n, rng)
    labels = rng.integers(0, len(CLASSES), n_windows)
    for i, c in enumerate(labels):
        _event(CLASSES[c], window, bg, slice(i * window, (i + 1) * window), rng)
    offsets = {"light_lux": 0.0, "temperature_c": rng.normal(0, 0.3), "pressure_hpa": rng.normal(0, 0.5),
               "humidity_pct": rng.normal(0, 2.0)}
    noise = {"light_lux": 2.0, "temperature_c": 0.02, "pressure_hpa": 0.03, "humidity_pct": 0.1}
    out = {}
    for col in COLUMNS:
        v = bg[col] + offsets[col] + rng.normal(0, noise[col], n)
        if col == "light_lux":
            v = np.clip(v, 0, 65_535)
        if col == "humidity_pct":
            v = np.clip(v, 0, 100)
        out[col] = np.round(v / QUANTUM[col]) * QUANTUM[col]
    return out, np.repeat(labels, window)


def config(window: int) -> dict[str, Any]:
    return {"simulator": "tasknet_edge.data.sensors", "version": SIMULATOR_VERSION, "window": window,
            "period_s": PERIOD_S, "nodes": NODES, "windows_per_node": WINDOWS_PER_NODE, "seeds": SPLIT_SEEDS,
            "classes": list(CLASSES), "columns": list(COLUMNS)}


def simulate(window: int = 64, out_dir: str | None = None) -> Path:
    """Write the synthetic logs (once; reused while the simulator and its config are the same) and return
    their folder: ``<TASKNET_HOME>/data/sensors-sim-<hash>/{train,valid,test}/node_XX.csv``."""
    from tasknet_edge.models.store import tasknet_home
    cfg = config(int(window))
    digest = hashlib.sha256(json.dumps(cfg, sort_keys=True).encode()).hexdigest()[:12]
    final = Path(out_dir) if out_dir else tasknet_home() / "data" / f"sensors-sim-{digest}"
    if (final / "simulator.json").is_file():
        return final
    with atomic_dir(final) as tmp:
        for split, nodes in NODES.items():
            d = tmp / split
            d.mkdir()
            for node in range(nodes):
                seed = SPLIT_SEEDS[split] + node
                values, labels = simulate_node(WINDOWS_PER_NODE[split], int(window), seed)
                lines = ["time_s," + ",".join(COLUMNS) + ",label"]
                for i in range(len(labels)):
                    row = [f"{i * PERIOD_S:.0f}"] + [f"{values[c][i]:.2f}" for c in COLUMNS] + [CLASSES[labels[i]]]
                    lines.append(",".join(row))
                (d / f"node_{node:02d}.csv").write_text("\n".join(lines) + "\n")
        write_json(tmp / "simulator.json", {**cfg, "synthetic": True, "note": "SYNTHETIC data from "
                                            "tasknet_edge.data.sensors, not recordings"})
    os.utime(final)
    return final


def sensor_cnn(channels: int = 4, num_classes: int = 3, width: int = 32):
    """A compact 1-D CNN over (channels, 1, window) windows: convolutions along time only (1 x k kernels,
    mapped as CONV_2D on the Edge TPU), an nn.Sequential of named stages so it cuts by name.

    The first layer normalises nothing: the recipe standardises each channel (train-split statistics)."""
    from torch import nn

    def conv(cin: int, cout: int, stride: int) -> nn.Sequential:
        return nn.Sequential(nn.Conv2d(cin, cout, (1, 5), stride=(1, stride), padding=(0, 2), bias=False),
                             nn.BatchNorm2d(cout), nn.ReLU())

    return nn.Sequential(OrderedDict([
        ("stem", conv(channels, width // 2, 1)),
        ("stage1", conv(width // 2, width, 2)),
        ("stage2", conv(width, width, 2)),
        ("head", nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(width, num_classes))),
    ]))
