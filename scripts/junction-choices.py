#!/usr/bin/env python3
"""Where closed-loop runs leave the way at the first two bifurcations, by
target (manual/results.md, release 14): whether a policy's branch choice
there follows its goal. Reads the trials.csv of one or more `cathnav trial
--out` folders (pooled under one name):

    python3 scripts/junction-choices.py NAME=DIR[,DIR...] [NAME=DIR ...]

In every simulated anatomy the catheter comes in through the right external
iliac. At the first bifurcation P3 turns into the right internal iliac and
every other target goes on into the right common iliac; at the aortic
bifurcation P1 and P2 cross into the left common iliac and P4 to P9 go on
up the aorta. A policy that reads its goal there makes both choices by
target; one that does not makes them alike for every target.
"""
import csv
import sys

UP = ("P4", "P5", "P6", "P7", "P8", "P9")


def summary(rows):
    first = sum((r["target"] == "P3" and r["wrong_branch"] == "right common iliac") or (r["target"] != "P3" and r["wrong_branch"] == "right internal iliac") for r in rows)
    up = [r for r in rows if r["target"] in UP]
    crossed = sum(r["wrong_branch"] == "left common iliac" for r in up)
    left = [r for r in rows if r["target"] in ("P1", "P2")]
    climbed = sum(r["wrong_branch"] == "infrarenal aorta" for r in left)
    p3 = [r for r in rows if r["target"] == "P3"]
    p3_straight = sum(r["wrong_branch"] == "right common iliac" for r in p3)
    reached = sum(r["reached"] == "true" for r in rows)
    return (f"reached {reached} of {len(rows)}; wrong at the first bifurcation {first} (P3 on into the right common iliac {p3_straight} of {len(p3)}); "
            f"at the aortic bifurcation P4-P9 into the left common iliac {crossed} of {len(up)}, P1-P2 up the aorta {climbed} of {len(left)}")


if len(sys.argv) < 2:
    sys.exit(__doc__)
for arg in sys.argv[1:]:
    name, _, dirs = arg.partition("=")
    rows = []
    for d in dirs.split(","):
        with open(f"{d}/trials.csv") as f:
            rows += list(csv.DictReader(f))
    print(f"{name}: {summary(rows)}")
