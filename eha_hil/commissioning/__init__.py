"""Commissioning a rig: step tests, closed-loop frequency response, plant identification.

Pure analysis of what crosses the bus (the gateway's per-cycle records: encoder samples with
their age, the commands sent; the drive's status frames) and the excitations that produce it.
The runs themselves go through the gateway, its state machine and its safety, unchanged
(:mod:`eha_hil.commissioning.session`).
"""
