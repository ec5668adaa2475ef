"""The scanner wire protocol: profile records, framing, codec and the host client.

Knows nothing of the simulator; the firmware emulator (`ulscal.sim`) and the capture session
(`ulscal.capture`) build on it.
"""
