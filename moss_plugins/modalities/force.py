"""Fingertip force of a dexterous hand (N), one channel per finger actuator (Inspire RH56: 6)."""

from moss_core.specs import ModalitySpec

force = ModalitySpec(
    name="force",
    dim=6,
    units="N",
    channel_names=("little", "ring", "middle", "index", "thumb_bend", "thumb_rotate"),
    description="6-d fingertip force per hand; a bimanual robot carries 2 x 6",
)
