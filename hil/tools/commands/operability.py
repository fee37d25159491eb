"""``hil operability``: the sea-state envelope of the rig and gains over Hs x T, on Dask."""

from __future__ import annotations

import argparse

DESCRIPTION = ("Runs the closed loop of hil sim (vectorised batches as Dask tasks: a "
               "LocalCluster on 127.0.0.1, or --scheduler) over a grid of sea states and "
               "seeds; per cell error RMS/peak, error/heave, margins to the joint limits, "
               "spool saturation and whether it is operable. Writes operability.csv, "
               ".json and a heatmap .png. Exit: 0 done, 2 configuration error.")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from hil.tools.operability import add_operability_arguments

    add_operability_arguments(p)


def run(a: argparse.Namespace) -> int:
    from hil.tools.operability import main_operability

    return main_operability(a)
