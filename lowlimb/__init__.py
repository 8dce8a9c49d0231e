"""lowlimb: a Pinocchio-based musculoskeletal model of the lower limb with a crossed
four-bar knee (Farhat et al.), for knee-rehabilitation robot control."""

__version__ = "0.1.0"
