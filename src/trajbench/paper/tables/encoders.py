"""Table III: the prior and recognition networks of the first row that enters
``table3_encoders``, from its model's ``encoder_summary()``, beside the paper's."""

from __future__ import annotations

from trajbench.models.registry import create_model
from trajbench.paper.inputs import Inputs
from trajbench.paper.tables.common import placeholder_table
from trajbench.paper.tables.latent_size import run_overrides
from trajbench.reports import tables
from trajbench.reports.render import Table

TITLE = "Table III. Prior and recognition networks."


def table3(inp: Inputs) -> Table:
    title = inp.wording("table3_encoders.title", TITLE)
    srow = next((r for r in inp.spec_rows if "table3_encoders" in r.tables), None)
    if srow is None:
        return placeholder_table(
            "table3_encoders", title, "no row of the spec enters table3_encoders"
        )
    options = run_overrides(inp, srow.name) if srow.kind == "trained" else dict(srow.options)
    model = create_model(srow.model, **options)
    summary = getattr(model, "encoder_summary", None)
    if not callable(summary):
        return placeholder_table(
            "table3_encoders",
            title,
            f"{srow.model} has no encoder_summary() method yet; Table III is generated from "
            "it, never typed by hand",
        )
    return tables.encoder_table(summary(), model=srow.model)
