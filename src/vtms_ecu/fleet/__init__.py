"""Fleet scale: replay and calibration of many recordings at once, on Dask distributed.

Layers (imports go down): `spec` (which recordings), `tasks` (the per-recording work, a plain
function), `store` (the Parquet dataset and its completion markers), `runner` (the Dask job),
`calibrate` (one vehicle fitted to many recordings), `report` (Markdown + PNG), `generate`
(recordings for tests and benchmarks). Dask is an optional extra (`pip install vtms-ecu[fleet]`);
nothing outside this package and `cli/fleet.py` imports it.
"""
