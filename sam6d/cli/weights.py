"""``sam6d weights`` (list, download, verify checkpoints) and ``sam6d backends``."""

from __future__ import annotations


def _add_weights_parser(sub) -> None:
    """``sam6d weights list|download|verify``: the checkpoint table, fetching and checking files."""
    w = sub.add_parser("weights", help="list, download and verify model checkpoints")
    wsub = w.add_subparsers(dest="weights_command", required=True)
    folder_help = "weights folder (default: $SAM6D_WEIGHTS or ~/.cache/sam6d/weights)"
    s = wsub.add_parser("list", help="every known checkpoint: file, size, checksum, source, present or not")
    s.add_argument("--weights-dir", "--dir", dest="dir", default=None, help=folder_help)
    s = wsub.add_parser("download", help="fetch checkpoints (resumable, size/checksum verified)")
    s.add_argument("names", nargs="+", metavar="NAME", help="names from `sam6d weights list`")
    s.add_argument("--dir", "--weights-dir", dest="dir", default=None, help=folder_help)
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s = wsub.add_parser("verify", help="check the size and checksum of downloaded checkpoints")
    s.add_argument("names", nargs="*", metavar="NAME", help="names to check (default: every known file)")
    s.add_argument("--dir", "--weights-dir", dest="dir", default=None, help=folder_help)


def cmd_backends(args) -> int:
    from ..stages import backend_table

    print(backend_table())
    return 0


def cmd_weights(args) -> int:
    from .. import weights as W
    from ..errors import InputError
    from ..weights_fetch import download

    if args.weights_command == "list":
        print("\n".join(W.describe(args.dir)))
        return 0
    if args.weights_command == "download":
        for name, path in download(args.names, args.dir, progress=not args.no_progress).items():
            print(f"{name}: {path}")
        return 0
    statuses = W.verify(args.names or None, args.dir)
    for st in statuses.values():
        print(f"{st.name:<14} {st.status:<17} {st.path.name}: {st.detail}")
    bad = [st.name for st in statuses.values() if not st.ok and (args.names or st.status != "missing")]
    if bad:
        where = f" --dir {args.dir}" if args.dir else ""
        raise InputError(
            f"{len(bad)} file(s) failed verification; fetch them again with "
            f"`sam6d weights download {' '.join(bad)}{where}`"
        )
    return 0
