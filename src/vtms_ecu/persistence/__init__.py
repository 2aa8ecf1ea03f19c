"""Stored model state across key-off: the file format, the file on disk, the start decision.

fileformat  the versioned, checksummed JSON document (never pickle)
store       atomic replacement, reading with a verdict, bad files set aside
warmstart   the pure start decision (propagate over the soak, check, or start fresh)
runtime     what the service calls: load, plan, save in the background, the start gate
"""
