# Configuration of sample_logs/forest_loop.mcap (see README.md here); other options default.
sim:
  moving_objects: 2   # two people walking through the forest
