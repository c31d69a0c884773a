"""The verifier's forward under each inference backend, side by side in one process, as docs/performance.md reports
it: eager (the nn.Module), torch.compile, TorchScript (trace + freeze + optimize_for_inference), the fused path
(learned/fused.py, the default of ``LearnedVerifier.score``), and the fused path traced or compiled in turn.

Each backend maps one ready :class:`ContextBatch` (N candidates of one recorded state) to (logit, Â); the batch is
built beforehand, so this times the forward alone (``safefilter bench verifier`` times the whole ``score``). The
backends run in alternating blocks of calls over the same inputs, so that they share the machine's load. "build"
is the construction plus the first call of each input shape: the compile or trace time. ONNX Runtime is not
measured: it is not a dependency of the project.

Run::

    .venv/bin/python docs/examples/verifier_backends.py --checkpoint data/defaults/filter
    .venv/bin/python docs/examples/verifier_backends.py --checkpoint data/defaults/filter_state
"""

from __future__ import annotations

import argparse
import time
import warnings
from collections.abc import Callable

import numpy as np
import torch

from safefilter.eval.bench.verifier import bench_profile, bench_verifier_model, close_envs, recorded_states
from safefilter.learned.batch import ContextBatch
from safefilter.learned.fused import FusedForward
from safefilter.learned.model import VerifierModel

#: A backend: ready batch -> (B, 2) float32, column 0 the logit and column 1 Â.
Forward = Callable[[ContextBatch], torch.Tensor]


class _Eager(torch.nn.Module):
    """The nn.Module's forward with the two outputs in one tensor (a module, so that TorchScript sees its weights)."""

    def __init__(self, model: VerifierModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, batch: ContextBatch) -> torch.Tensor:
        return torch.stack(self.model(batch), dim=1)


def eager(model: VerifierModel) -> Forward:
    return _Eager(model).eval()


def fused(model: VerifierModel) -> Forward:
    return FusedForward(model)


def compiled(forward: Forward) -> Forward:
    """``torch.compile`` (inductor, default mode); it compiles on the first call of each input shape."""
    return torch.compile(forward)


class _OnTensors(torch.nn.Module):
    """A forward of the batch's tensors only, for TorchScript (the instructions are fixed per trace)."""

    def __init__(self, forward: Forward, instructions: list[str], uses_image: bool) -> None:
        super().__init__()
        self.run, self.instructions, self.uses_image = forward, instructions, uses_image

    def forward(self, states: torch.Tensor, chunks: torch.Tensor, images: torch.Tensor) -> torch.Tensor:
        return self.run(ContextBatch(self.instructions, states, chunks, images if self.uses_image else None))


def scripted(forward: Forward) -> Forward:
    """``torch.jit.trace`` + ``freeze`` + ``optimize_for_inference``, one trace per (N, instruction): a trace
    fixes the shapes and the instruction's tokens."""
    traces: dict[tuple[int, str], torch.jit.ScriptModule] = {}

    def run(batch: ContextBatch) -> torch.Tensor:
        uses_image = batch.images is not None
        images = batch.images if uses_image else torch.zeros(1)
        key = (len(batch), batch.instructions[0])
        if key not in traces:
            module = _OnTensors(forward, list(batch.instructions), uses_image).eval()
            traced = torch.jit.trace(module, (batch.states, batch.chunks, images), check_trace=False)
            traces[key] = torch.jit.optimize_for_inference(torch.jit.freeze(traced))
        return traces[key](batch.states, batch.chunks, images)

    return run


#: name -> builder of the model's forward.
BACKENDS: dict[str, Callable[[VerifierModel], Forward]] = {
    "eager (nn.Module)": eager,
    "torch.compile (eager model)": lambda model: compiled(eager(model)),
    "TorchScript (eager model)": lambda model: scripted(eager(model)),
    "fused (learned/fused.py)": fused,
    "fused + TorchScript": lambda model: scripted(fused(model)),
    "fused + torch.compile": lambda model: compiled(fused(model)),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default="data/defaults/filter", help="a pretrained filter folder")
    parser.add_argument("--calls", type=int, default=1000, help="timed calls per backend and N")
    parser.add_argument("--block", type=int, default=50, help="consecutive calls of one backend")
    parser.add_argument("--skip", nargs="*", default=[], help="backends to leave out (substrings of their names)")
    args = parser.parse_args()
    warnings.filterwarnings("ignore", category=FutureWarning)  # TorchScript's deprecation notices
    warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)  # the trace fixes the shapes: on purpose
    verifier, source = bench_verifier_model(args.checkpoint)  # sets one torch thread
    recorded = recorded_states(20, profile=bench_profile(args.checkpoint), with_image=verifier.uses_image)
    rng = np.random.default_rng(0)
    inputs = {
        n: [verifier.make_batch(rng.normal(0.0, 0.01, (n, 5, 7)), state) for state, _, _ in recorded] for n in (1, 5)
    }
    close_envs(recorded)
    model = verifier.model
    backends: dict[str, Forward] = {}
    build: dict[str, float] = {}
    with torch.inference_mode():
        reference = {n: [eager(model)(batch) for batch in batches] for n, batches in inputs.items()}
        gaps: dict[str, float] = {}
        for name, builder in BACKENDS.items():
            if any(part in name for part in args.skip):
                continue
            start = time.perf_counter()
            forward = builder(model)
            outputs = {n: [forward(batch) for batch in batches] for n, batches in inputs.items()}
            build[name] = time.perf_counter() - start
            backends[name] = forward
            gaps[name] = max(
                float((got - want).abs().max()) for n in inputs for got, want in zip(outputs[n], reference[n])
            )
        times = {(name, n): [] for name in backends for n in inputs}
        for n, batches in inputs.items():
            for block in range(0, args.calls, args.block):
                for name, forward in backends.items():
                    for i in range(block, min(block + args.block, args.calls)):
                        batch = batches[i % len(batches)]
                        start = time.perf_counter()
                        forward(batch)
                        times[name, n].append(time.perf_counter() - start)
    print(f"{source}, {args.calls} calls per backend and N, 1 torch thread")
    print("| backend | N = 1 p50 | N = 5 p50 | max abs diff to eager (logit, Â) | build + first calls |")
    print("|---|---|---|---|---|")
    for name in backends:
        p50 = [np.median(times[name, n]) * 1e3 for n in inputs]
        print(f"| {name} | {p50[0]:.3f} ms | {p50[1]:.3f} ms | {gaps[name]:.1e} | {build[name]:.2f} s |")


if __name__ == "__main__":
    main()
