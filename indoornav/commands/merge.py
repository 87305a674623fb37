"""`indoornav merge ID_A ID_B --into ID`: join two maps built apart into a new map. The
photos of ID_B are grown into ID_A's current version (its frame; both maps' GCPs), and
the result, with its navigation, is published as the first version of ID. Refused (exit 2,
nothing published) when the maps share no overlap or too little of it, with the reason.
Runs the worker's merge job in this process (workers/handlers.py run_merge)."""

from __future__ import annotations

import json
import uuid


def register(sub) -> None:
    p = sub.add_parser("merge", help="join two maps built apart into a new map")
    p.add_argument("map_a", help="the first map (its frame is kept)")
    p.add_argument("map_b", help="the second map (its photos join the first)")
    p.add_argument("--into", required=True, dest="map_id", help="id of the new, merged map")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=_merge)


def _merge(args) -> int:
    from contracts import mapstore
    from contracts.schemas import MergeJobMessage
    from contracts.settings import get_settings
    from indoornav.cli import UserError
    from indoornav.commands.build import ConsoleRecords, print_summary
    from workers.handlers import JobContext, JobFailed, run_merge

    try:
        msg = MergeJobMessage(job_id=uuid.uuid4().hex, map_id=args.map_id,
                              sources=[args.map_a, args.map_b])  # fmt: skip
    except ValueError as exc:
        raise UserError(str(exc)) from None
    if args.map_a == args.map_b:
        raise UserError("a map cannot be merged with itself")
    records = ConsoleRecords()
    try:
        result = run_merge(msg, JobContext(records, msg.job_id), get_settings(), wait_s=3600.0)
    except (JobFailed, mapstore.MapBusy) as exc:
        raise UserError(str(exc)) from None
    finally:
        records.close()
    out = {"map_id": args.map_id, "version": result["version"], **result["summary"]}
    out["navigation"] = result.get("navigation")
    out.pop("bundle_dir", None)
    if args.json:
        print(json.dumps(out))
        return 0
    print_summary(out, False)
    m = out["merge"]
    print(f"  merged: {m['joined_b']} of {m['registered_b']} registered photos of "
          f"{args.map_b} joined {args.map_a}; {len(m['renamed'])} renamed")  # fmt: skip
    return 0
