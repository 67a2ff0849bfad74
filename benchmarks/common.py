"""Helpers shared by the benchmarks: machine description, timing, JSON output."""

from __future__ import annotations

import json
import pathlib
import statistics
import time

import jax

from ctxpose_jax.utils.machine import describe

RESULTS = pathlib.Path(__file__).resolve().parent / "results"


def machine() -> dict:
    """What the numbers were measured on (:func:`ctxpose_jax.utils.machine.describe`)."""
    return describe()


def time_call(fn, *args, repeats: int = 15, warmup: int = 2) -> dict:
    """Median and spread (ms) of ``fn(*args)``, blocking on the result."""
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(1e3 * (time.perf_counter() - start))
    return {
        "median_ms": statistics.median(times),
        "min_ms": min(times),
        "max_ms": max(times),
        "repeats": repeats,
    }


def save(name: str, payload: dict) -> pathlib.Path:
    """Prints the payload and writes it to ``benchmarks/results/NAME.json``."""
    RESULTS.mkdir(exist_ok=True)
    payload = {"benchmark": name, "machine": machine(), **payload}
    text = json.dumps(payload, indent=2)
    print(text)
    path = RESULTS / f"{name}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(text + "\n")
    tmp.replace(path)
    return path
