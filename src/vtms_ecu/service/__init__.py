"""The daemon: a deterministic core (:mod:`.core`) wired to CAN by a thin shell (:mod:`.daemon`).

Modules: :mod:`.clock` (monotonic and fake clocks), :mod:`.core` (frames in, frames out, the
model and the supervision), :mod:`.daemon` (bus, scheduler, signals, systemd), :mod:`.notify`
(sd_notify), :mod:`.vehicle_sim` (the vehicle simulator), :mod:`.demo` (both on one simulated
clock), :mod:`.lean` (importing python-can without the offline tools), :mod:`.bench`.
"""
