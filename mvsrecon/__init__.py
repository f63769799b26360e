"""mvsrecon: photos to dense coloured point clouds with learned multi-view stereo."""

__version__ = "0.1.0"
