"""``trajbench export-windows``: the exact windows a predictor must answer, observed frames
only, for models that live in other code bases (the file format: docs/plugins.md)."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser(
        "export-windows",
        help="write the windows of a split (observed frames only, with window ids) as JSON",
        description=__doc__,
    )
    p.add_argument("--scene", required=True, help="a scene, comma-separated scenes, or 'all'")
    p.add_argument("--split", choices=("test", "val"), default="test")
    p.add_argument("--out", required=True, help="folder for <scene>.windows.json")
    p.add_argument("--data-root", default=None, help="data folder (default $TRAJBENCH_DATA)")
    p.add_argument("--strict", action="store_true", help="windows may not span frame gaps")
    p.set_defaults(func=run)


def run(args) -> int:
    # imported here, so that `trajbench export-windows --help` stays cheap (issue 23)
    from trajbench.bench.run_eval import parse_scenes
    from trajbench.datasets.export import export_windows
    from trajbench.datasets.scenes import load_split, resolve_data_root

    data_root = resolve_data_root(args.data_root)
    for scene in parse_scenes(args.scene):
        windows = load_split(data_root, scene, args.split, strict=args.strict)
        path = export_windows(windows, args.out, scene=scene, split=args.split)
        print(f"{scene}/{args.split}: {len(windows)} windows -> {path}")
    return 0
