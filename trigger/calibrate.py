"""Choosing the trigger's two levels on the training split (``eevact calibrate-trigger``).

The rule (docs/design.md, "The trigger"): the integer reference runs every training
recording from its first event, as ``eevact evaluate`` does, and the readout's input ``a``
(the Dense before it, int ``(T, N, classes)``) is kept. The readout itself is then
*replayed* on that input, exactly (the compiled rule of the reference,
:func:`eevact.sim.kernels.readout_chunk`, with the arming rule of ``rest_steps``), for each
candidate level:

1. **early level** ``vth_early``: the lowest candidate at which, over the recordings whose
   readout crosses it at all, the Top-``K`` classes (highest membranes) at the first
   crossing hold the true class in at least ``early_hit`` of them, and at least
   ``coverage`` of all recordings cross (the final trigger switched off while choosing);
2. **mean level** ``vth_mean`` (with that early level, which decides when the readout
   rests): the lowest candidate at which the class of the first final trigger is the true
   class in at least ``final_hit`` of the recordings that trigger, and at least
   ``coverage`` of all recordings trigger.

Candidates are ``CANDIDATES`` quantiles of what the recordings reach (the peak membrane;
the peak running mean), so the search adapts to the network's scale. Where no candidate
meets its hit rate, the one with the highest hit rate among those with enough coverage is
taken and ``met`` says false. Levels given by the user are kept as they are (``chosen_by``:
``"user"``). Everything, rule parameters included, goes into the artifact's
``metadata["trigger"]``.
"""
from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from eevact.errors import InputError
from eevact.quantize.ir import REST_STEPS_MAX, STATE_MAX, VTH_BITS, VTH_SHIFT, LIReadout

#: Candidate levels tried per threshold.
CANDIDATES = 96
#: The rest floor from idle streams: this quantile of the highest class membrane over the
#: settled idle steps (1.0: the highest; any idle crossing would be a false early trigger).
IDLE_QUANTILE = 1.0
#: Idle steps this long after an idle segment starts are left out of the rest floor: the
#: network still answers the action before (its pipeline and membranes lag).
IDLE_SETTLE_US = 250_000
#: Default rest: 250 quiet steps (0.5 s at 2 ms bins) re-arm the trigger.
REST_STEPS = 250
#: Evidence windows ``W`` tried for the final trigger (``M_rest = vth_mean·W``), in steps.
EVIDENCE_STEPS = (0, 25, 50, 100, 200)


@dataclass(frozen=True)
class TriggerRule:
    """The calibration's parameters (fractions in [0, 1])."""
    early_hit: float = 0.8
    final_hit: float = 0.8
    coverage: float = 0.5
    top_k: int = 5
    rest_steps: int = REST_STEPS

    def check(self, n_classes: int) -> "TriggerRule":
        for name in ("early_hit", "final_hit", "coverage"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise InputError(f"--{name.replace('_', '-')} must be a fraction in [0, 1], got {value}")
        if not 1 <= self.top_k <= n_classes:
            raise InputError(f"--top-k must be in 1..{n_classes} (the classes), got {self.top_k}")
        if not 1 <= self.rest_steps <= REST_STEPS_MAX:
            raise InputError(f"--rest-steps must be in 1..{REST_STEPS_MAX}, got {self.rest_steps}")
        return self


def collect_readout_input(net, dataset, batch_size: int = 8, progress: bool = True
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The readout's input over every recording of ``dataset``: ``a`` int32
    ``(T, N, classes)`` (zero past each recording's end), labels ``(N,)``, lengths ``(N,)``."""
    from torch.utils.data import DataLoader
    from tqdm import tqdm

    from eevact.eventdata.dataset import collate_padded
    from eevact.sim.reference import run_reference

    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, collate_fn=collate_padded)
    parts, labels, lengths = [], [], []
    for frames, y, n in tqdm(loader, desc="calibrate (reference)", unit="batch", disable=not progress):
        pieces = []

        def keep(b0, t0, name, node, ins, recorded, pieces=pieces):
            if name == net.output_name:
                pieces.append(ins[0].to(torch.int32))
        run_reference(net, frames, count_synops=False, observe=keep)
        parts.append(torch.cat(pieces).numpy())
        labels.append(y.numpy())
        lengths.append(n.numpy())
    T = max(p.shape[0] for p in parts)
    a = np.zeros((T, sum(p.shape[1] for p in parts), parts[0].shape[2]), dtype=np.int32)
    b = 0
    for p in parts:
        a[:p.shape[0], b:b + p.shape[1]] = p
        b += p.shape[1]
    return a, np.concatenate(labels), np.concatenate(lengths)


def with_levels(node: LIReadout, vth_early: int, vth_mean: int, early_on: bool, mean_on: bool,
                rest_steps: int, latency: int, startup: bool, M_rest: int = 0) -> LIReadout:
    """A copy of the readout with these settings.

    A trigger (``rest_steps > 0``) starts as it restarts (``S_init = 0``, ``M_init = M_rest``):
    the quantizer's start-up offsets make ``S − M`` exact from the step the pipeline's first
    output arrives, but before it they hold ``(latency − 1 − t)·(vth_mean − v_bias)``, which
    would fire the final trigger in the first steps whenever ``vth_mean`` is above the
    bias-only membrane. Without arming the quantizer's ``M_init = −vth_mean·latency`` is
    kept in step with ``vth_mean`` (``startup``: the quantizer cancelled the start-up)."""
    if rest_steps:
        S_init, M_init = np.zeros_like(np.asarray(node.S_init)), int(M_rest)
    else:
        S_init, M_init = node.S_init, -int(vth_mean) * int(latency) if startup else 0
    return dataclasses.replace(node, vth_early=int(vth_early), vth_mean=int(vth_mean),
                               early_on=int(early_on), mean_on=int(mean_on),
                               rest_steps=int(rest_steps), M_rest=int(M_rest) if rest_steps else 0,
                               S_init=S_init, M_init=M_init)


def replay(node: LIReadout, a: np.ndarray) -> dict[str, np.ndarray]:
    """The readout ``node`` on the recorded input ``a``: its ``v``, ``S``, ``early``,
    ``mean`` int64 ``(T, N, classes)`` (the reference's own compiled rule)."""
    from eevact.sim.kernels import readout_chunk
    from eevact.sim.reference import DECAY_UNITY, ReadoutState

    T, N, n = a.shape
    s = ReadoutState.initial(node, N)
    v, S, M, armed, sent, q = (x.numpy().copy() for x in (s.v, s.S, s.M, s.armed, s.early_sent, s.q))
    out = {k: np.empty((T, N, n), dtype=np.int64) for k in ("v", "S", "early", "mean")}
    keep = DECAY_UNITY - np.asarray(node.dv, dtype=np.int64).reshape(-1)
    bias = np.asarray(node.bias, dtype=np.int64).reshape(-1)
    readout_chunk(a.astype(np.int64), keep, bias, int(node.vth_early) << VTH_SHIFT,
                  int(node.vth_mean), bool(node.early_on), bool(node.mean_on),
                  int(node.rest_steps), int(node.M_rest), v, S, M, armed, sent, q,
                  out["v"], out["S"], out["early"], out["mean"], (1 << (int(node.state_bits) - 1)) - 1)
    return out


def _first(events: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Per recording, the first step (< its length) with any event, −1 if none."""
    T = events.shape[0]
    fired = events.any(axis=2) & (np.arange(T)[:, None] < lengths[None, :])
    first = fired.argmax(axis=0)
    return np.where(fired.any(axis=0), first, -1)


def early_scores(out, labels, lengths, top_k: int) -> tuple[float, float, int]:
    """(hit rate, coverage, crossings): the Top-K set at each recording's first early event."""
    first = _first(out["early"], lengths)
    crossed = np.flatnonzero(first >= 0)
    if crossed.size == 0:
        return 0.0, 0.0, 0
    v = out["v"][first[crossed], crossed]                      # (crossed, classes)
    top = np.argsort(-v, axis=1, kind="stable")[:, :top_k]
    hit = (top == labels[crossed, None]).any(axis=1)
    return float(hit.mean()), crossed.size / labels.size, int(crossed.size)


def final_scores(out, labels, lengths) -> tuple[float, float, int, float | None]:
    """(hit rate, coverage, triggers, median step of the first final event): the class of
    each recording's first final event (several crossing at once: the highest membrane, as
    ``eevact stream`` names it)."""
    first = _first(out["mean"], lengths)
    fired = np.flatnonzero(first >= 0)
    if fired.size == 0:
        return 0.0, 0.0, 0, None
    crossed = out["mean"][first[fired], fired].astype(bool)
    v = np.where(crossed, out["v"][first[fired], fired], np.iinfo(np.int64).min)
    hit = v.argmax(axis=1) == labels[fired]
    return float(hit.mean()), fired.size / labels.size, int(fired.size), float(np.median(first[fired]))


def _candidates(peaks: np.ndarray, lo: int, hi: int) -> list[int]:
    qs = np.quantile(peaks, np.linspace(0.0, 0.98, CANDIDATES))
    return sorted({int(np.clip(q, lo, hi)) for q in qs})


def _choose(rows: list[dict], hit: float, coverage: float) -> tuple[dict, bool]:
    ok = [r for r in rows if r["coverage"] >= coverage]
    met = [r for r in ok if r["hit"] >= hit]
    if met:
        return met[0], True
    pool = ok or rows
    return max(pool, key=lambda r: (r["hit"], r["coverage"])), False


def calibrate(node: LIReadout, a: np.ndarray, labels: np.ndarray, lengths: np.ndarray,
              rule: TriggerRule, vth_early: int | None = None, vth_mean: int | None = None,
              evidence_steps: int | None = None, *, latency: int = 0, startup: bool = False,
              rest_floor: dict | None = None) -> dict:
    """The levels by the module's rule; returns ``metadata["trigger"]``: ``rule``,
    ``rest_floor``, ``vth_early``, ``vth_mean``, ``evidence_steps`` (``W``: ``M_rest =
    vth_mean·W``), and per level ``{"chosen_by", "hit", "coverage", "met", "curve": [{"level",
    "hit", "coverage"[, "evidence_steps", "latency_steps"]}, …]}``."""
    rule = rule.check(int(node.n_classes))

    def run(early, mean, early_on, mean_on, rest, window=0):
        return replay(with_levels(node, early, mean, early_on, mean_on, rest, latency, startup,
                                  int(mean) * int(window)), a)

    result = {"rule": {**asdict(rule), "split": "train", "source": "clips", "recordings": int(labels.size),
                       "candidates": CANDIDATES}, "rest_floor": rest_floor}
    valid = np.arange(a.shape[0])[:, None] < lengths[None, :]
    vth_max = (1 << VTH_BITS) - 1
    if vth_early is None:
        v = run(vth_max, STATE_MAX, False, False, 0)["v"]
        peaks = np.where(valid[..., None], v, 0).max(axis=(0, 2)) >> VTH_SHIFT
        lowest = 1 if rest_floor is None else min(vth_max, (int(rest_floor["v"]) >> VTH_SHIFT) + 1)
        rows = []
        for level in _candidates(peaks, lowest, vth_max):
            hit, cov, _ = early_scores(run(level, STATE_MAX, True, False, rule.rest_steps),
                                       labels, lengths, rule.top_k)
            rows.append({"level": level, "hit": round(hit, 4), "coverage": round(cov, 4)})
        best, met = _choose(rows, rule.early_hit, rule.coverage)
        vth_early = best["level"]
        result["early"] = {"chosen_by": "rule", "hit": best["hit"], "coverage": best["coverage"],
                           "met": met, "curve": rows}
    else:
        hit, cov, _ = early_scores(run(vth_early, STATE_MAX, True, False, rule.rest_steps),
                                   labels, lengths, rule.top_k)
        result["early"] = {"chosen_by": "user", "hit": round(hit, 4), "coverage": round(cov, 4),
                           "met": hit >= rule.early_hit and cov >= rule.coverage, "curve": []}
    windows = EVIDENCE_STEPS if evidence_steps is None else (int(evidence_steps),)
    if vth_mean is None:
        # candidates span what the running mean of v from the first step reaches
        v = run(vth_early, STATE_MAX, False, False, 0)["v"]
        mean = np.cumsum(np.where(valid[..., None], v, 0), axis=0) // \
            np.arange(1, a.shape[0] + 1)[:, None, None]
        peaks = np.where(valid[..., None], mean, 0).max(axis=(0, 2))
        rows, picks = [], []
        for window in windows:
            part = []
            for level in _candidates(peaks, 0, STATE_MAX):
                hit, cov, _, lat = final_scores(run(vth_early, level, True, True, rule.rest_steps,
                                                    window), labels, lengths)
                part.append({"level": level, "evidence_steps": int(window), "hit": round(hit, 4),
                             "coverage": round(cov, 4), "latency_steps": lat})
            picks.append(_choose(part, rule.final_hit, rule.coverage))
            rows += part
        met_picks = [p for p, ok in picks if ok]
        if met_picks:  # the quickest of the windows that meet the targets
            best, met = min(met_picks, key=lambda r: (r["latency_steps"], r["level"])), True
        else:
            best, met = max((p for p, _ in picks), key=lambda r: (r["hit"], r["coverage"])), False
        vth_mean, window = best["level"], best["evidence_steps"]
        result["final"] = {"chosen_by": "rule", "hit": best["hit"], "coverage": best["coverage"],
                           "latency_steps": best["latency_steps"], "met": met, "curve": rows}
    else:
        window = windows[0] if evidence_steps is not None else 0
        hit, cov, _, lat = final_scores(run(vth_early, vth_mean, True, True, rule.rest_steps,
                                            window), labels, lengths)
        result["final"] = {"chosen_by": "user", "hit": round(hit, 4), "coverage": round(cov, 4),
                           "latency_steps": lat,
                           "met": hit >= rule.final_hit and cov >= rule.coverage, "curve": []}
    result["vth_early"], result["vth_mean"] = int(vth_early), int(vth_mean)
    result["evidence_steps"] = int(window)
    result["M_rest"] = int(vth_mean) * int(window)
    return result


def readout_context(net) -> tuple[LIReadout, int, bool]:
    """The readout node, its latency from the input, and whether the quantizer cancelled the
    pipeline's start-up in it (then ``M_init`` follows ``vth_mean``)."""
    startup = bool(net.metadata.get("quantization", {}).get("startup", {}).get("readout", False))
    return net.nodes[net.output_name], int(net.latency()[net.output_name]), startup


def apply_trigger(net, trigger: dict) -> None:
    """Writes the levels and ``rest_steps`` into ``net``'s readout (both triggers on) and the
    calibration into ``net.metadata["trigger"]`` (with ``top_k`` at its top level)."""
    node, latency, startup = readout_context(net)
    net.nodes[net.output_name] = with_levels(node, trigger["vth_early"], trigger["vth_mean"], True,
                                             True, trigger["rule"]["rest_steps"], latency, startup,
                                             trigger["M_rest"])
    net.metadata["trigger"] = {**trigger, "top_k": int(trigger["rule"]["top_k"])}


def rest_floor_zero_input(net, steps: int = 2000) -> dict:
    """The highest membrane of any class while the network sees no events for ``steps``
    steps (the bias alone): the least the early level must exceed for the trigger to rest."""
    from eevact.sim.reference import run_reference

    shape = tuple(net.nodes[net.input_name].shape)
    v = run_reference(net, np.zeros((steps, 1, *shape), dtype=np.uint8),
                      count_synops=False).readout["v"]
    return {"source": "zero input", "steps": int(steps), "v": int(v.max())}


def rest_floor_from_streams(net, root, split: str = "train", progress: bool = True) -> dict:
    """The :data:`IDLE_QUANTILE` quantile of the highest class membrane over the steps of the
    ``idle`` segments of the ``split`` streams in the stream folder ``root`` (``eevact data
    synth --streams``): sensor noise and nothing else, which the early level must exceed for
    the trigger to rest between actions (:func:`eevact.trigger.calibrate_streams.idle_floor`;
    the streams binned and run as ``eevact stream`` runs them)."""
    from eevact.eventdata.events import Encoding
    from eevact.trigger.calibrate_streams import idle_floor, run_streams, stream_membranes, train_entries

    streams = run_streams(net, train_entries(net, root, split), progress)
    node = net.nodes[net.output_name]
    return idle_floor([stream_membranes(node, s).max(axis=1) for s in streams], streams,
                      Encoding.from_dict(net.encoding).bin_us, split, root)


def write_calibration_plot(trigger: dict, path) -> Path:
    """One panel per level over the candidates, the chosen level marked: for clips the hit
    rate and coverage with their targets; for streams (``rule.source == "streams"``) the
    false triggers per idle and per background minute with their budgets (left axis) and
    the fraction of actions caught (right axis: early, with a trigger and with the class in
    its Top-K set; final, with the right class; the final curve at the chosen window)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from eevact.atomic import atomic_path

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    rule = trigger["rule"]
    panels = ((axes[0], "early", trigger["vth_early"], "vth_early (compared as << 6)"),
              (axes[1], "final", trigger["vth_mean"], "vth_mean (state units)"))
    for ax, key, chosen, unit in panels:
        if rule.get("source") == "streams":
            _stream_panel(ax, trigger, key)
        else:
            _clip_panel(ax, trigger, key)
        ax.axvline(chosen, color="k", lw=1, label=f"chosen {chosen} ({trigger[key]['chosen_by']})")
        ax.set_xlabel(unit)
        ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
    return path


def _clip_panel(ax, trigger: dict, key: str) -> None:
    rule = trigger["rule"]
    title = (f"early level (Top-{rule['top_k']} hit at the first crossing)" if key == "early"
             else "mean level (class of the first final trigger)")
    curve = trigger[key]["curve"]
    if curve:
        x = [r["level"] for r in curve]
        ax.plot(x, [r["hit"] for r in curve], label="hit rate", color="tab:green")
        ax.plot(x, [r["coverage"] for r in curve], label="coverage", color="tab:blue")
    ax.axhline(rule["early_hit" if key == "early" else "final_hit"], color="tab:green", ls=":", lw=0.8)
    ax.axhline(rule["coverage"], color="tab:blue", ls=":", lw=0.8)
    ax.set_ylim(0, 1.02)
    ax.set_title(title, fontsize=9)


def _stream_panel(ax, trigger: dict, key: str) -> None:
    rule = trigger["rule"]
    budget = rule[f"max_false_{key}"]
    curve = [r for r in trigger[key]["curve"]
             if key == "early" or r["evidence_steps"] == trigger["evidence_steps"]]
    right = ax.twinx()
    if curve:
        x = [r["level"] for r in curve]
        ax.plot(x, [r["false_idle"] for r in curve], color="tab:red", label="false / idle min")
        ax.plot(x, [r["false_background"] for r in curve], color="tab:orange",
                label="false / background min")
        caught = ((("detected", "with an early trigger"), ("hit", f"Top-{rule['top_k']} hit"))
                  if key == "early" else (("detected", "with a final trigger"),
                                          ("correct_rate", "right class")))
        for (field, label), color in zip(caught, ("tab:blue", "tab:green")):
            right.plot(x, [r[field] or 0.0 for r in curve], color=color, ls="--",
                       label=f"actions {label}")
    ax.axhline(budget["idle"], color="tab:red", ls=":", lw=0.8)
    ax.axhline(budget["background"], color="tab:orange", ls=":", lw=0.8)
    ax.ticklabel_format(axis="x", style="sci", scilimits=(-4, 4))
    ax.set_ylabel("false triggers per minute", fontsize=8)
    right.set_ylim(0, 1.02)
    right.set_ylabel("fraction of actions", fontsize=8)
    right.legend(fontsize=7, loc="upper right")
    ax.set_title("early level (final off)" if key == "early" else
                 f"mean level (window {trigger['evidence_steps']} steps, both on)", fontsize=9)
