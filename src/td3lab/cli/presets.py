"""`td3lab presets`: the presets and every value they set, or one preset's TOML file."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("presets", help="list the presets and every value they set")
    p.add_argument("name", nargs="?", help="print this preset's TOML file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from td3lab.config import PAPER_PRESETS, PRESETS, preset_path, resolve

    if args.name:
        print(preset_path(args.name).read_text(), end="")
        return 0
    cfgs = {name: resolve(algo=name) for name in PRESETS}
    columns = [
        ("critics", lambda c: c.n_critics),
        ("delay", lambda c: c.policy_delay),
        (
            "target noise",
            lambda c: (
                f"{c.target_policy_noise}±{c.target_noise_clip}"
                if c.target_policy_noise
                else "none"
            ),
        ),
        ("hidden", lambda c: "-".join(map(str, c.network.hidden))),
        ("activation", lambda c: c.network.activation),
        ("batch norm", lambda c: "yes" if c.network.batch_norm else "no"),
        ("TD7 parts", lambda c: "all" if c.sale and c.lap and c.policy_checkpoints else "none"),
    ]
    rows = [["preset", *(name for name, _ in columns)]]
    rows += [[name, *(str(f(c)) for _, f in columns)] for name, c in cfgs.items()]
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        print("  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)).rstrip())
    shared = cfgs["td3"].to_dict()
    paper = [cfgs[name] for name in PAPER_PRESETS]
    differing = {k for k in shared if any(c.to_dict()[k] != shared[k] for c in paper)}
    print("\nshared by the paper's five presets (td7's own values: td3lab presets td7):")
    for k, v in shared.items():
        if k not in differing:
            print(f"  {k} = {v}")
    print("\nfull values: td3lab presets NAME")
    return 0
