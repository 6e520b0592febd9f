"""The real cell's devices on ronaf's wire profiles: the ATI Net F/T, OpenIGTLink (PLUS in, 3D Slicer out)."""
