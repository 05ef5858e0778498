"""Bus room: CAN frames in (decoding, sample assembly), our output frames out, log files.

Degrees and raw integers exist only here, at the bus edge. Imports estimation and config only.
"""
