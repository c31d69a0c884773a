"""What every bench report shares: its title (target, date, machine) and latency percentiles."""

from __future__ import annotations

import os
import platform
import time

import numpy as np


def machine_description() -> str:
    """CPU model and core count, for the performance log."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as stream:
            for line in stream:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"


def report_title(target: str) -> str:
    """The Markdown title of a bench report: the target, today's date and the machine."""
    return f"# safefilter bench {target} ({time.strftime('%Y-%m-%d')}, {machine_description()})"


def percentiles_ms(times: np.ndarray) -> str:
    """The median and 99th percentile of latencies given in [s], printed in [ms]."""
    return f"p50 {np.median(times) * 1e3:7.3f} ms   p99 {np.percentile(times, 99) * 1e3:7.3f} ms"
