"""`apap-mi edit`: a browser editor for the edit of a mesh (viser): click the surface to add handles and
anchors, drag the handles' targets, run APAP with a live preview beside ARAP and L_h only, save
edit.json. Binds to 127.0.0.1 by default: on a remote machine, forward the port
(ssh -L 8080:localhost:8080 HOST) and open the URL on your own."""

from __future__ import annotations

import argparse
import signal
from pathlib import Path

from apap_mi.commands.deform import add_config_arguments, config_from_args, given_config_fields


def add_parser(sub) -> None:
    p = sub.add_parser("edit", help="edit handles and anchors in the browser, run and compare", description=__doc__)
    p.add_argument("mesh", type=Path, help="mesh file (OBJ/PLY/OFF/GLB)")
    p.add_argument("--edit", type=Path, help="edit JSON to start from (as `apap-mi deform --edit` reads it)")
    p.add_argument("--out", type=Path, help="folder of edit.json and the runs (default: out/edit/<mesh name>)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1: this machine only; 0.0.0.0 opens it to the network)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080; the next free one if it is taken)")
    add_config_arguments(p)  # the panel starts from these; the others apply to every run
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import time

    from apap_mi.commands._common import check_out_folder
    from apap_mi.errors import readable_file

    readable_file(args.mesh, "mesh file")
    if args.out is not None:
        check_out_folder(args.out)
    config_from_args(args).validate()  # a bad flag fails before the server starts
    overrides = given_config_fields(args)
    from apap_mi.editor.app import EditorApp  # viser: only once the inputs are known to be good

    app = EditorApp(args.mesh, args.edit, args.out, host=args.host, port=args.port, overrides=overrides)
    # SIGTERM (`kill PID`) stops it as Ctrl-C does: a run in progress is left resumable. An editor started
    # in the background of a script has SIGINT ignored (the shell's rule), and this is how it is stopped.
    previous = signal.signal(signal.SIGTERM, _interrupt)
    print(f"[apap-mi] editor at {app.url} (output folder {app.out}); Ctrl-C to stop", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        print("\n[apap-mi] stopping the editor")
    finally:
        app.stop()
        signal.signal(signal.SIGTERM, previous)
    print("[apap-mi] editor stopped", flush=True)
    return 0


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt
