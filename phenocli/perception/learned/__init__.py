"""The learned BEV detector (paper III-A-1, 3D-ODN's role): rasters, network, training, inference."""
