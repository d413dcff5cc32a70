"""Edge TPU facts in one place: the on-chip parameter budget, the emulated compiler's identity and the
constants of the latency ESTIMATE.  Sources: shared/notes/edgetpu.md (Coral documentation, the
google-coral/edgetpu issue tracker, coral.ai/docs/edgetpu/benchmarks).

Numpy- and torch-free: the CLI reads defaults from here at start-up.
"""

from __future__ import annotations

MIB = 1024 * 1024

# On-chip memory is 8 MB; the room the real compiler offers parameters varies by model (real logs: usually
# 6.9-7.9 MiB, sometimes 1.1-1.9 MiB).  6 MiB is a conservative default; every command lets a user change it.
DEFAULT_ON_CHIP_BUDGET_MIB = 6.0
DEFAULT_ON_CHIP_BUDGET_BYTES = int(DEFAULT_ON_CHIP_BUDGET_MIB * MIB)

EMULATED_COMPILER_VERSION = "16.0.384591198"  # the last edgetpu_compiler release; embeds a TF ~2.5 TFLite

# --- Edge TPU latency ESTIMATE -------------------------------------------------------------------------
# t = MACs / EDGETPU_MACS_PER_S + (max(0, param_bytes - budget) + input_bytes + output_bytes) / USB_BYTES_PER_S
# EDGETPU_MACS_PER_S: calibrated on Coral's published latencies (coral.ai/docs/edgetpu/benchmarks, USB 3
#   host): MobileNet v1 (569 M MACs, Howard et al. 2017) 2.4 ms, MobileNet v2 (300 M MACs, Sandler et al.
#   2018) 2.6 ms; after taking off the 224x224x3 input transfer (0.38 ms) that is 0.28 and 0.135 T MAC/s,
#   geometric mean ~0.2 T MAC/s (shared/notes/edgetpu.md: "effective about 0.1-0.25 T MAC/s").
# USB_BYTES_PER_S: ASSUMED practical USB 3 bulk throughput (5 Gbit/s link, ~400 MB/s usable); parameters
#   that do not fit the on-chip cache are streamed over it on every inference.  USB 2 hosts are ~4x
#   slower (edgetpu #151, #497): pass usb_bytes_per_s=100e6.
# Check: ResNet-50 (4.1 G MACs, 25.6 M params, ~19 MB past a 6 MiB cache) -> 20.5 + 48 + 0.4 = ~69 ms
#   against Coral's 49 ms: this is an order-of-magnitude figure, not a measurement.
EDGETPU_MACS_PER_S = 0.2e12
USB_BYTES_PER_S = 400e6
EDGETPU_MODEL = {
    "formula": "ms = 1e3 * (robot_macs / macs_per_s + (max(0, robot_param_bytes_int8 - budget_bytes) "
               "+ input_bytes + payload_bytes) / usb_bytes_per_s)",
    "macs_per_s": EDGETPU_MACS_PER_S,
    "usb_bytes_per_s": USB_BYTES_PER_S,
    "sources": "macs_per_s calibrated to coral.ai/docs/edgetpu/benchmarks (MobileNet v1 2.4 ms / 569 M MACs, "
               "v2 2.6 ms / 300 M MACs, USB 3); usb_bytes_per_s assumed (USB 3 bulk); budget per "
               "shared/notes/edgetpu.md; ResNet-50 check gives ~69 ms vs 49 ms measured",
    "caveats": "ESTIMATE: ignores ops that fall back to the CPU, activation limits, compiler caching decisions",
}


def edgetpu_estimate_ms(macs: int, param_bytes: int, input_bytes: int, output_bytes: int, *,
                        budget_bytes: int = DEFAULT_ON_CHIP_BUDGET_BYTES, macs_per_s: float = EDGETPU_MACS_PER_S,
                        usb_bytes_per_s: float = USB_BYTES_PER_S) -> float:
    """Edge TPU latency ESTIMATE in ms (formula and sources: ``EDGETPU_MODEL``)."""
    streamed = max(0, param_bytes - budget_bytes)
    return 1e3 * (macs / macs_per_s + (streamed + input_bytes + output_bytes) / usb_bytes_per_s)
