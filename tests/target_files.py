"""Target files the tests share: the Panda's default target as a table of its own."""

#: The Panda's default target (its robot file's [target]) with a taught goal file.
PART = """[target]
family = "tag36h11"
ids = [10, 11, 12, 13, 14, 15]
size = 0.045
tags = [
  [-0.09, 0.07, 0.0, 0.0, 0.0, 0.0],
  [0.0, 0.07, 0.0, 0.0, 0.0, 0.0],
  [0.09, 0.07, 0.0, 0.0, 0.0, 0.0],
  [-0.09, -0.07, 0.0, 0.0, 0.0, 0.0],
  [0.0, -0.07, 0.0, 0.0, 0.0, 0.0],
  [0.09, -0.07, 0.0, 0.0, 0.0, 0.0],
]
pose = [0.575, -0.275, 0.35, 0.0, 0.0, 0.4]
taught = "goal.toml"
"""
