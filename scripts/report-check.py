#!/usr/bin/env python3
"""An independent count of a trial's episodes (issue 42), with the Python
`mcap` reader (in .venv): per target, the marked episodes, the reached ones
(marked succeeded), and the ticks whose intervention flag is set. The
tests compare it with `cathnav report`'s CSV.

    .venv/bin/python scripts/report-check.py DIR    # prints JSON
"""
import json
import pathlib
import sys

from mcap.reader import make_reader


def count(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta, outcome = {}, "unmarked"
        for m in reader.iter_metadata():
            if m.name == "cathnav.episode":
                meta = dict(m.metadata)
            if m.name == "cathnav.outcome":
                outcome = m.metadata.get("outcome", "unmarked")
        f.seek(0)
        takeovers = 0
        for _schema, channel, message in make_reader(f).iter_messages(topics=["/ticks"]):
            takeovers += bool(json.loads(message.data).get("intervention"))
    return meta.get("scenario"), outcome, takeovers


def main():
    out = {}
    for p in sorted(pathlib.Path(sys.argv[1]).rglob("*.mcap")):
        target, outcome, takeovers = count(p)
        if outcome == "unmarked":
            continue
        t = out.setdefault(target, {"attempts": 0, "reached": 0, "takeovers": 0})
        t["attempts"] += 1
        t["reached"] += outcome == "succeeded"
        t["takeovers"] += takeovers
    print(json.dumps(out, sort_keys=True))


if __name__ == "__main__":
    main()
