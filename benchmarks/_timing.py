"""Timing helpers shared by the benchmark scripts (plain scripts printing tables)."""

from __future__ import annotations

import time

import numpy as np


def time_call(fn, *, n: int = 2000, warmup: int = 200) -> dict:
    """Median and 99th percentile (µs) of ``n`` calls of ``fn`` after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    ts = np.empty(n)
    pc = time.perf_counter
    for i in range(n):
        t0 = pc()
        fn()
        ts[i] = pc() - t0
    ts *= 1e6
    return {"median_us": float(np.median(ts)), "p99_us": float(np.percentile(ts, 99)), "n": n}


def print_table(title: str, rows: list[tuple], header: tuple) -> None:
    print(f"\n{title}")
    widths = [max(len(str(h)), *(len(_fmt(r[i])) for r in rows)) for i, h in enumerate(header)]
    print("  ".join(str(h).ljust(w) for h, w in zip(header, widths)))
    print("  ".join("-" * w for w in widths))
    for r in rows:
        print("  ".join(_fmt(v).ljust(w) for v, w in zip(r, widths)))


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1e-2 or abs(v) >= 1e5 else f"{v:.2f}"
    return str(v)
