"""The benchmark's report: the issue's targets with the measured values (`targets`) and the
printed summary (`format_table`), both read from the results dict alone.
"""
from __future__ import annotations

from typing import Any

__all__ = ["ORIGINAL_ITERATION_BY_HOST", "ORIGINAL_ITERATION_S", "format_table", "original_iteration_s", "targets"]

# One training iteration of the original PyTorch code at batch 28 (its own classes with the
# authors' R2R arguments, a stand-in simulator over the real graphs, 2048-d features), measured
# alternating with egp_jax's `r2r` step on two 2-core host classes of this project: 19.05 s on
# the Intel Xeon @ 2.00GHz of 2026-12-16 (rollout 5.56 s, backward and Adam 13.30 s), and 22.53 s
# on the AMD EPYC of 2026-12-21 (3 repetitions each, alternated; egp_jax's `r2r` 6.85 s there).
# Keyed by the CPU model string as `provenance.cpu_model()` reads it (a prefix); a ratio to the
# original is reported only on a host class it was measured on.
ORIGINAL_ITERATION_BY_HOST = {"Intel(R) Xeon(R) Processor @ 2.00GHz": 19.05, "AMD EPYC": 22.53}
ORIGINAL_ITERATION_S = ORIGINAL_ITERATION_BY_HOST["Intel(R) Xeon(R) Processor @ 2.00GHz"]  # the first host's


def original_iteration_s(cpu: str | None) -> tuple[str, float] | None:
    """The host class and the original's iteration seconds measured on it for CPU model `cpu`
    (None: the original was never measured on this host class)."""
    for host, seconds in ORIGINAL_ITERATION_BY_HOST.items():
        if cpu and cpu.startswith(host):
            return host, seconds
    return None


def _against_original(results: dict, seconds: float) -> str:
    original = original_iteration_s(results.get("machine", {}).get("cpu"))
    if original is None:
        return "the original PyTorch code was not measured on this host class"
    host, theirs = original
    return f"the original PyTorch code's {theirs} s on this host class ({host}) is {theirs / seconds:.2f}x that"


def targets(results: dict) -> dict[str, Any]:
    """The issue's targets, each with the measured value and whether it holds."""
    out = {}
    it = results["train"]["iteration"]["median_s"]
    original = original_iteration_s(results.get("machine", {}).get("cpu"))
    if original is None:
        out["iteration_b28_s (reported: the original was not measured on this host class)"] = {"value": it, "holds": None}
    else:
        host, seconds = original
        out[f"iteration_b28_s <= {seconds / 10:.2f} (10x the original's {seconds} s on {host})"] = {
            "value": it, "speedup_over_original": seconds / it, "original_s": seconds, "holds": it <= seconds / 10}
        out[f"iteration_b28_s <= {seconds / 5:.2f} (5x, the first milestone)"] = {"value": it, "holds": it <= seconds / 5}
    frac = results["train"]["step"]["flops_per_s"] / results["matmul"]["flops_per_s"]
    out["train_step_fraction_of_matmul (reported)"] = {"value": frac, "holds": None}
    if "real_work" in results["train"]["step"]:
        out["train_step_real_work (reported)"] = {"value": results["train"]["step"]["real_work"], "holds": None}
    sizes = sorted(results["rollout"], key=int)
    ratios = [results["rollout"][k]["speedup_stream_over_host"] for k in sizes]
    out["streamed rollout >= 2x the host loop at every batch"] = {"value": ratios, "holds": all(r >= 2 for r in ratios)}
    if results.get("presets"):
        r = results["presets"]["egp_over_local"]
        out["EGP / local train step (synth) < 3"] = {"value": r, "holds": r < 3}
    c = results["train"]["step"]["compile"]["total_s"]
    out["train_step_compile_s < 30"] = {"value": c, "holds": c < 30}
    worst = max(results["rollout"][k][name]["total_s"] for k in sizes for name in ("compile", "compile_stream"))
    out["rollout_compile_s < 20 (worst batch)"] = {"value": worst, "holds": worst < 20}
    proxy = results["scaling"]["proxy"]
    if len(proxy) > 1:
        r = proxy[-1]["median_s"] / proxy[0]["median_s"]
        out[f"proxy_time_N{proxy[-1]['nodes']} / N{proxy[0]['nodes']} (reported)"] = {"value": r, "holds": None}
        if proxy[0].get("parts") and proxy[-1].get("parts"):
            flat = proxy[-1]["parts"]["op_ratio_to_smallest"]["GNN_P"]
            out["GNN_P op time N_max / N_min, flat (<= 1.5)"] = {"value": flat, "holds": flat <= 1.5}
        per = [p["memory_per_node_edge"] for p in proxy]
        out["proxy_memory_at_most_linear (bytes per N+E not growing)"] = {
            "value": per, "holds": per[-1] <= 1.1 * per[0]}
    return out


def format_table(results: dict) -> str:
    """The printed summary of `results` (see README.md for each number)."""
    gflops = lambda x: x / 1e9  # noqa: E731
    m, mm = results["machine"], results["matmul"]
    lines = [
        f"machine: {m['cpu']}, {m['cores']} cores, jax {m['jax']} ({m['backend']}), {m['date']}",
        f"load average at start {m['load_start']}, at end {m.get('load_end')}; XLA_FLAGS={m.get('xla_flags')!r}",
        f"matmul {mm['size']}^3 f32: {gflops(mm['flops_per_s']):.1f} GFLOP/s (median {mm['median_s'] * 1e3:.1f} ms)",
        "",
        "rollout (Mode.ARGMAX)  episodes  stream ep/s  jit ep/s  scan ep/s  host ep/s  stream/host  jit/host"
        "  compile s (jit, stream)  scan GFLOP/s  %matmul  same traj (jit, stream)",
    ]
    for k in sorted(results["rollout"], key=int):
        r = results["rollout"][k]
        lines.append(
            f"  batch {k:>4}           {r['episodes']:5d}  {r['jit_stream']['episodes_per_s']:11.2f}"
            f"  {r['jit']['episodes_per_s']:8.2f}   {r['jit_scan']['episodes_per_s']:8.2f}"
            f"   {r['host']['episodes_per_s']:8.2f}  {r['speedup_stream_over_host']:11.2f}"
            f"  {r['speedup_jit_over_host']:8.2f}  {r['compile']['total_s']:8.1f}, {r['compile_stream']['total_s']:5.1f}"
            f"          {gflops(r['flops_per_s_scan']):10.2f}  {100 * r['flops_per_s_scan'] / mm['flops_per_s']:6.1f}%"
            f"  {100 * r['agreement']['same_trajectory']:5.1f}%, {100 * r['agreement_stream']['same_trajectory']:5.1f}%")
    for k in sorted(results["rollout"], key=int):
        w = results["rollout"][k]["work"]
        lines.append(
            f"  batch {k:>4} work (mean over batches): decisions {w['decisions_needed_by_batch']:.1f}/"
            f"{w['decisions_computed']:.0f} needed, route updates {w['route_updates_needed_by_batch']:.1f}/"
            f"{w['route_updates_computed']:.0f} needed by the batch "
            f"({w['route_updates_needed_per_episode']:.2f} per episode); {w['mean_decisions']:.2f} decisions and "
            f"{w['mean_route_hops']:.2f} hops per decision on average")
    st, it = results["train"]["step"], results["train"]["iteration"]
    lines += [
        "",
        f"train step batch {st['batch']}: {st['median_s']:.3f} s, compile {st['compile']['total_s']:.1f} s, "
        f"{gflops(st['flops']['total']):.1f} GFLOP -> {gflops(st['flops_per_s']):.2f} GFLOP/s "
        f"({100 * st['flops_per_s'] / mm['flops_per_s']:.1f}% of matmul), "
        f"compiled memory {st['memory']['total'] / 2 ** 30:.2f} GiB",
    ]
    if "forward" in results["train"]:
        fw = results["train"]["forward"]
        lines.append(f"  of which forward (rollout SAMPLE + loss): {fw['median_s']:.3f} s, "
                     f"compile {fw['compile']['total_s']:.1f} s, {gflops(fw['flops']['total']):.1f} GFLOP")
    lines += [
        f"full training iteration batch {it['batch']}: {it['median_s']:.3f} s "
        f"(compile {it['compile']['total_s']:.1f} s); " + _against_original(results, it["median_s"]),
    ]
    if "real_work" in st:
        rw = st["real_work"]
        lines.append(f"  real work: {100 * rw['active_decisions']:.1f}% of the scanned decisions belong to running "
                     f"episodes, {100 * rw.get('real_node_slots_scanned', rw['real_node_slots']):.1f}% of the "
                     f"planner's node slots hold their real nodes ({100 * rw['real_node_slots']:.1f}% at full capacity)")
    pr = results.get("presets")
    if pr:
        lines += ["", "presets (train steps alternated in one process)   median s   compile s   batch   real slots"]
        for name, r in pr["rows"].items():
            rw = r.get("real_work")
            slots = (f"{100 * rw['real_node_slots_scanned']:5.1f}% ({100 * rw['real_node_slots']:.1f}% at full capacity)"
                     if rw else "")
            lines.append(f"  {name:<46} {r['median_s']:8.3f}   {r['compile']['total_s']:8.1f}   {r['batch']:5d}   {slots}")
        lines.append(f"  EGP / local: {pr['egp_over_local']:.2f}x")
    bd = results["breakdown"]
    if bd:
        lines += ["", f"breakdown (batch {bd['batch']}, jit + vmap, capacity N, E = {tuple(bd['capacity'])}, "
                      f"{bd['num_route_updates']} route updates)   ms    compile s   GFLOP/s"]
        for name, p in bd["pieces"].items():
            lines.append(f"  {name:<40} {p['median_s'] * 1e3:9.2f}   {p['compile_s']:8.1f}   "
                         f"{gflops(p['flops_per_s']):7.2f}")
    sc = results["scaling"]
    lines += ["", f"scaling (planner fwd+bwd, batch {sc['batch']}, E = 2N)   N      ms     MiB   t/t(N0)"]
    for mode in ("proxy", "full_graph"):
        for r in sc[mode]:
            lines.append(f"  {mode:<42} {r['nodes']:5d} {r['median_s'] * 1e3:8.1f} "
                         f"{r['memory']['total'] / 2 ** 20:7.1f}   {r['time_ratio_to_smallest']:6.2f}")
    if sc["proxy"] and "parts" in sc["proxy"][0]:
        lines.append("  proxy planner's parts (share of op time x median ms; op time / at N0):  GNN_L  GNN_P  rest")
        for r in sc["proxy"]:
            est, ratio = r["parts"]["est_ms"], r["parts"]["op_ratio_to_smallest"]
            lines.append(f"    N = {r['nodes']:5d}   " + "  ".join(
                f"{k} {est[k]:7.1f} ms ({ratio[k]:4.2f}x)" for k in ("GNN_L", "GNN_P", "rest")))
    lines += ["", "targets"]
    for name, t in results["targets"].items():
        value = t["value"]
        if isinstance(value, dict):
            shown = ", ".join(f"{k} {v:.3g}" for k, v in value.items())
        else:
            shown = ", ".join(f"{x:.3g}" for x in value) if isinstance(value, list) else f"{value:.3g}"
        mark = "info" if t["holds"] is None else ("ok" if t["holds"] else "MISS")
        lines.append(f"  [{mark}] {name}: {shown}")
    return "\n".join(lines)
