"""Viz service: records the bus traffic into a rerun recording (file and/or live viewer)."""
