"""Environment perception (paper III-A): ground and terrain, BEV rasters, plant instances,
rows and the graph map."""
