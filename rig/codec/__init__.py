"""The CAN matrix (``dbc/transmission_hil.dbc``): the only code that packs and unpacks frames.

>>> from rig.codec import Codec, CounterCheck
>>> codec = Codec()
>>> msg = codec.encode("HIL_DutyCmd", {"PCSV_Duty": 10.0, "SOL_Duty": 100.0, "Cmd_Tick": 0})
>>> frame = codec.decode(msg)
>>> frame.name, frame.signals["SOL_Duty"], frame.counter
('HIL_DutyCmd', 100.0, 0)
>>> CounterCheck().check(frame)
'ok'
"""

from rig.codec.codec import COUNTER_MODULUS, DLC, Codec, Frame, FrameTemplate
from rig.codec.sequence import CounterCheck, Unwrapper

__all__ = ["COUNTER_MODULUS", "DLC", "Codec", "CounterCheck", "Frame", "FrameTemplate", "Unwrapper"]
