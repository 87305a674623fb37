"""`indoornav scene generate|contact-sheet`."""

from __future__ import annotations

import json


def register(sub) -> None:
    p = sub.add_parser("scene", help="rendered indoor scenes with ground truth")
    ss = p.add_subparsers(dest="scene_command", required=True)
    g = ss.add_parser(
        "generate", help="render a library-like room, its photos and its ground truth"
    )
    g.add_argument("--seed", type=int, default=1)
    g.add_argument(
        "--size",
        choices=["small", "full", "varied", "tworooms", "large"],
        default="small",
        help="small/full: fixed layouts; varied: a layout drawn from the seed; tworooms: two "
        "rooms joined by a bare corridor (a map made to fragment); large: the full layout "
        "twice in one 50 m hall, about 600 photos (the mapping benchmark's largest)",
    )
    g.add_argument(
        "--floors",
        type=int,
        default=1,
        metavar="N",
        help="N >= 2: a building of N storeys (small floors) joined by stairs and a lift, "
        "its ground truth per floor (levels); 1: one room",
    )
    g.add_argument("--out", required=True, help="output directory (an existing render is reused)")
    g.add_argument("--workers", type=int, default=None, help="render processes (default: up to 2)")
    g.add_argument("--json", action="store_true", help="print the scene summary as JSON")
    g.add_argument(
        "--changed",
        type=int,
        default=0,
        metavar="K",
        help="also render the room after K changes (furniture moved, removed or added, one "
        "wall's posters replaced) into OUT/changed-K: photos of the changed area, queries "
        "and ground truth of the new state",
    )
    g.set_defaults(func=_generate)
    c = ss.add_parser(
        "contact-sheet", help="write a PNG of a few photos beside the true floor plan"
    )
    c.add_argument("scene_dir")
    c.add_argument("--out", default=None, help="PNG path (default SCENE_DIR/contact_sheet.png)")
    c.set_defaults(func=_contact_sheet)


def _generate(args) -> int:
    from pathlib import Path

    from indoornav.cli import UserError
    from pipeline.scene.generate import generate, generate_changed

    if args.changed < 0:
        raise UserError("--changed needs a number of changes, 1 or more")
    if args.floors < 1:
        raise UserError("--floors needs a number of storeys, 1 or more")
    if args.floors > 1 and args.size != "small":
        raise UserError("--floors N >= 2 builds small floors: use --size small")
    if args.floors > 1 and args.changed:
        raise UserError("--changed is for one-floor scenes")
    if args.floors > 1:
        meta = generate(
            args.out, seed=args.seed, size=args.size, workers=args.workers, floors=args.floors
        )
    else:
        meta = generate(args.out, seed=args.seed, size=args.size, workers=args.workers)
    metas = [(args.out, meta)]
    if args.changed:
        out = Path(args.out) / f"changed-{args.changed}"
        try:
            changed = generate_changed(
                out, seed=args.seed, size=args.size, changed=args.changed, workers=args.workers
            )
        except ValueError as exc:
            raise UserError(str(exc)) from None
        metas.append((str(out), changed))
    if args.json:
        print(json.dumps(meta if len(metas) == 1 else {**meta, "changed_state": metas[1][1]}))
    else:
        for where, m in metas:
            c = m["counts"]
            print(
                f"{where}: {c['images']} photos, {c['queries']} queries ({m['scene']}, seed {m['seed']})"
            )
    return 0


def _contact_sheet(args) -> int:
    from pathlib import Path

    from indoornav.cli import UserError
    from pipeline.scene.contact_sheet import write_contact_sheet

    d = Path(args.scene_dir)
    if not (d / "ground_truth" / "images.json").exists():
        raise UserError(f"{d} is not a rendered scene (no ground_truth/images.json)")
    out = write_contact_sheet(d, args.out or d / "contact_sheet.png")
    print(out)
    return 0
