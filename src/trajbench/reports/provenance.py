"""Provenance blocks: where each number in a report came from, as markdown.

Reads the dict that ``trajbench.bench.provenance.provenance()`` stores in every
``EvalResult`` (commit, dirty, dirty_files, trajbench_version, torch_version, machine,
seeds, config, data_sha256, data_pipeline, created) and tolerates missing keys, so old
results still render (a result without ``data_pipeline`` predates it: version 1). Pure:
the report's own timestamp is passed in, never read from the clock.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from typing import Any

from tabulate import tabulate

from trajbench.protocols.results import EvalResult


def canonical_json(obj: Any) -> str:
    """Sorted keys, fixed separators: equal configs give equal text and digests."""
    return json.dumps(obj, sort_keys=True, indent=2, ensure_ascii=False, default=str)


def digest(obj: Any, length: int = 12) -> str:
    """Short sha256 of the canonical JSON of ``obj``."""
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()[:length]


def data_digest(data_sha256: Mapping[str, str] | str | None) -> str:
    """One digest for a set of data files: sha256 over sorted ``sha  path`` lines.

    The same lines ``sha256sum`` prints, so a reader can recompute it from SHA256SUMS.
    """
    if not data_sha256:
        return "unknown"
    if isinstance(data_sha256, str):
        return data_sha256
    lines = "".join(f"{sha}  {path}\n" for path, sha in sorted(data_sha256.items()))
    return hashlib.sha256(lines.encode()).hexdigest()


def data_pipeline(prov: Mapping[str, Any]) -> int:
    """``trajbench.datasets.PIPELINE_VERSION`` the record was made with; 1 if it predates it."""
    return int(prov.get("data_pipeline", 1))


def short_commit(prov: Mapping[str, Any]) -> str:
    """The first 12 hex digits of the commit, with ``+dirty`` for changed code."""
    return str(prov.get("commit") or "unknown")[:12] + ("+dirty" if prov.get("dirty") else "")


def _commit_text(prov: Mapping[str, Any]) -> str:
    commit = str(prov.get("commit") or "unknown")
    text = f"`{commit}`"
    if prov.get("dirty"):
        files = prov.get("dirty_files")
        where = f": {', '.join(f'`{f}`' for f in files)}" if files else ""
        text += f" (working tree had uncommitted changes{where})"
    return text


def machine_text(machine: Mapping[str, Any] | str | None) -> str:
    """``cpu, N cores, T torch threads, platform, Python v`` from ``machine()``'s dict."""
    if not machine:
        return "unknown"
    if isinstance(machine, str):
        return machine
    parts = [str(machine.get("cpu") or "unknown CPU")]
    if machine.get("cpu_count") is not None:
        parts.append(f"{machine['cpu_count']} cores")
    if machine.get("torch_threads") is not None:
        n = machine["torch_threads"]
        parts.append(f"{n} torch thread{'' if n == 1 else 's'}")
    if machine.get("platform"):
        parts.append(str(machine["platform"]))
    if machine.get("python"):
        parts.append(f"Python {machine['python']}")
    busy = machine.get("loaded")
    if isinstance(busy, Mapping):  # bench.timing's mark of a busy machine (issue 23)
        parts.append(
            f"MEASURED UNDER LOAD (load average {busy.get('min')} to {busy.get('max')}; "
            "times inflated)"
        )
    return ", ".join(parts)


def _seeds_text(seeds: Sequence[int] | None) -> str:
    return ", ".join(str(s) for s in seeds) if seeds else "none recorded"


def provenance_markdown(
    prov: Mapping[str, Any],
    *,
    title: str = "Provenance",
    include_timestamp: bool = True,
    generated_at: str | None = None,
) -> str:
    """One provenance block: a key/value table, then the data files and config folded."""
    data = prov.get("data_sha256")
    n_files = len(data) if isinstance(data, Mapping) else (1 if data else 0)
    items = [
        ("Commit", _commit_text(prov)),
        ("trajbench", str(prov.get("trajbench_version", "unknown"))),
        ("torch", str(prov.get("torch_version", "unknown"))),
        ("Data pipeline", f"v{data_pipeline(prov)}"),
        ("Machine", machine_text(prov.get("machine"))),
        ("Seeds", _seeds_text(prov.get("seeds"))),
        ("Data", f"{n_files} files, sha256 of the sorted list `{data_digest(data)}`"),
        ("Config", f"`{digest(prov.get('config', {}))}` (sha256 of its canonical JSON)"),
    ]
    if include_timestamp:
        items.append(("Created", str(prov.get("created", "unknown"))))
        if generated_at is not None:
            items.append(("Report generated", generated_at))
    table = tabulate(items, headers=["", ""], tablefmt="pipe", disable_numparse=True)
    parts = [f"### {title}", "", table, ""]
    if isinstance(data, Mapping) and data:
        lines = "\n".join(f"{sha}  {path}" for path, sha in sorted(data.items()))
        parts += _details("Data files (sha256)", "text", lines)
    parts += _details("Config", "json", canonical_json(prov.get("config", {})))
    return "\n".join(parts)


def _details(summary: str, lang: str, body: str) -> list[str]:
    return [
        f"<details><summary>{summary}</summary>",
        "",
        f"```{lang}",
        body,
        "```",
        "",
        "</details>",
        "",
    ]


def results_provenance_markdown(
    results: Sequence[EvalResult],
    *,
    title: str = "Provenance of the results",
    include_timestamps: bool = True,
    generated_at: str | None = None,
) -> str:
    """One row per result (sorted), then each distinct config once, keyed by digest."""
    header = ["Model", "Weights", "Protocol", "K", "Seeds", "Commit", "torch", "Pipeline", "Data"]
    header.append("Config")
    if include_timestamps:
        header.append("Created")
    rows = []
    configs: dict[str, Any] = {}
    for r in sorted(results, key=lambda r: (r.model, r.weights, r.protocol, r.k)):
        p = r.provenance
        cfg = r.config or p.get("config", {})
        configs[digest(cfg)] = cfg
        row = [
            r.model,
            r.weights or "—",
            r.protocol,
            str(r.k),
            _seeds_text(r.seeds),
            f"`{short_commit(p)}`",
            str(p.get("torch_version", "unknown")),
            f"v{data_pipeline(p)}",
            f"`{data_digest(p.get('data_sha256'))[:12]}`",
            f"`{digest(cfg)}`",
        ]
        if include_timestamps:
            row.append(str(p.get("created", "unknown")))
        rows.append(row)
    parts = [f"### {title}", ""]
    if include_timestamps and generated_at is not None:
        parts += [f"Report generated {generated_at}.", ""]
    parts += [tabulate(rows, headers=header, tablefmt="pipe", disable_numparse=True), ""]
    machines = sorted({machine_text(r.provenance.get("machine")) for r in results})
    parts += [f"Machines: {'; '.join(machines) or 'unknown'}.", ""]
    for key in sorted(configs):
        parts += _details(f"Config `{key}`", "json", canonical_json(configs[key]))
    return "\n".join(parts)
