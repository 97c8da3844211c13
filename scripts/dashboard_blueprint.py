#!/usr/bin/env python3
"""Write a Rerun blueprint (.rbl) that lays out the G-RL server's live dashboard.

The server (application id `grl-server`, server/src/dashboard.rs) logs per session under
`sessions/<session_id>/`. This layout:

    +-------------------------------------+------------------------------------+
    | 3-D: actions (solid orange) and     | return per episode                 |
    | references (green wireframe),       | tracking error                     |
    | component i at x = 3*i              | generation mean/best | sampling σ  |
    +-------------------------------------+------------------------------------+
    | text log                            |                                    |
    +-------------------------------------+------------------------------------+

Active timeline `episode` (`--timeline` to change); time panel collapsed to its playback
bar; blueprint and selection panels collapsed (all can be reopened in the viewer).

Usage (rerun-sdk 0.36.3, e.g. $HOME/.cache/grl-venv/bin/python):

    dashboard_blueprint.py [-o grl-dashboard.rbl] [--from RUN.rrd | --session ID ...]
    dashboard_blueprint.py --send rerun+http://127.0.0.1:9876/proxy --session ID

Then with the rerun CLI (0.36.3; .rrd/.rbl paths and gRPC URLs mix on one command line):

    rerun run.rrd grl-dashboard.rbl                  # a saved recording
    rerun --serve-web run.rrd grl-dashboard.rbl      # the same in a web viewer (:9090)
    rerun --connect rerun+http://127.0.0.1:9876/proxy grl-dashboard.rbl
                                                     # a server with dashboard sink `serve`
    rerun grl-dashboard.rbl                          # into the viewer already on :9876

Without `--connect`, `rerun` first probes its own --port (9876): if anything listens there
(a viewer, or the server's `serve` proxy) it streams its inputs to that and exits instead of
opening a window. So `rerun URL file.rbl` with the proxy on 9876 would feed the proxy, not
a viewer; use `--connect URL` (or `--port auto`). In a viewer: File > Open the .rbl or drop
it on the window. `--send URL` pushes the layout over gRPC: to a running viewer, or to the
server's `serve` proxy, which replays it to viewers that connect later. The newest
blueprint for `grl-server` replaces the previous one (the .rbl is saved make_active).

Why session ids (rerun 0.36.3 limits):
* View contents only support a `/**` suffix (`/sessions/**/returns` matches nothing), so
  the plots need literal `/sessions/<id>/...` paths: give the ids with `--session`, or let
  `--from RUN.rrd` read them from a recording. Without ids, the 3-D and log views still
  show every session (`/sessions/**`: a 3-D view only draws 3-D archetypes, a text log view
  only text logs), but all scalars share one plot.
* A view has no timeline of its own; each shows only data on the active timeline. The
  server logs everything on `episode` (the generation series and the log at the episode that
  completed the generation) and `generation`; actions also on `step`, so with `step` active
  only the 3-D view and the tracking error have data.
"""

from __future__ import annotations

import argparse
import sys

import rerun as rr
import rerun.blueprint as rrb

APPLICATION_ID = "grl-server"


def scan(rrd: str) -> tuple[list[str], int]:
    """The session ids (`/sessions/<id>/...`) in a recording and the most action components."""
    parts = [p.split("/") for p in {c.entity_path for c in rr.experimental.RrdReader(rrd).stream()}]
    parts = [p for p in parts if len(p) >= 4 and p[1] == "sessions"]
    comps = [int(p[4]) + 1 for p in parts if len(p) >= 5 and p[3] == "action" and p[4].isdigit()]
    return sorted({p[2] for p in parts}), max(comps, default=1)


def eye(components: int) -> rrb.EyeControls3D:
    """A camera on components 0..n-1 (at x = 0, 3, ..., 3(n-1)), far enough to show their size."""
    center, k = 1.5 * (components - 1), max(1.0, 0.6 * components)
    return rrb.EyeControls3D(look_target=[center, 0, 0], position=[center + 2.2 * k, -3.6 * k, 1.5 * k],
                             eye_up=[0, 0, 1])


def blueprint(sessions: list[str], components: int = 1, timeline: str = "episode") -> rrb.Blueprint:
    def plot(name: str, part: str) -> rrb.TimeSeriesView:
        contents = [f"/sessions/{s}/{part}" for s in sessions]
        return rrb.TimeSeriesView(name=name, origin="/", contents=contents)

    def scene(name: str, ids: list[str]) -> rrb.Spatial3DView:
        contents = [f"/sessions/{s}/{p}/**" for s in ids for p in ("action", "reference")]
        return rrb.Spatial3DView(name=name, origin="/", contents=contents or "/sessions/**",
                                 eye_controls=eye(components))

    title = "actions (solid), references (wireframe)"
    if len(sessions) > 1:  # sessions draw at the same place: one 3-D view per session
        scenes = rrb.Tabs(*(scene(f"{s}: {title}", [s]) for s in sessions))
    else:
        scenes = scene(f"{sessions[0] if sessions else 'All sessions'}: {title}", sessions)
    log = rrb.TextLogView(name="Log", origin="/", contents="/sessions/**")
    if sessions:
        plots = rrb.Vertical(
            plot("Return per episode", "returns"),
            plot("Tracking error (legend: component)", "tracking_error/**"),
            rrb.Horizontal(
                rrb.TimeSeriesView(name="Generation mean / best (timeline generation)", origin="/",
                                   contents=[f"/sessions/{s}/generation/{k}" for s in sessions
                                             for k in ("mean", "best")]),
                plot("Sampling σ (timeline generation)", "generation/sigma"),
            ),
        )
    else:
        plots = rrb.TimeSeriesView(name="All scalars (all sessions)", origin="/", contents="/sessions/**")
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Vertical(scenes, log, row_shares=[3, 1]), plots),
        rrb.TimePanel(timeline=timeline, state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        auto_views=False,
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-o", "--out", default="grl-dashboard.rbl", help="blueprint file to write")
    ap.add_argument("--send", metavar="URL", help="send to a viewer / gRPC proxy instead of writing a file")
    ap.add_argument("--session", action="append", default=[], metavar="ID", help="a session id (repeatable)")
    ap.add_argument("--from", dest="rrd", metavar="RUN.rrd",
                    help="take the session ids and the number of components from this recording")
    ap.add_argument("--components", type=int, help="action components to frame in 3-D (default 1)")
    ap.add_argument("--timeline", default="episode", help="active timeline (log_time shows every view)")
    a = ap.parse_args()
    found, components = scan(a.rrd) if a.rrd else ([], 1)
    sessions = sorted(set(a.session + found))
    bp = blueprint(sessions, a.components or components, a.timeline)
    if a.send:
        bp.connect_grpc(APPLICATION_ID, url=a.send)
        print(f"sent the dashboard blueprint to {a.send}", file=sys.stderr)
    else:
        bp.save(APPLICATION_ID, a.out)
        print(f"wrote {a.out} (sessions: {', '.join(sessions) or 'none given'})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
