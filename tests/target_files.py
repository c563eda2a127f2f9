"""Target files the tests share: the Panda's default target as a table of its own."""

#: The Panda's default target (its robot file's [target]): each tag's pose in the part's
#: frame and the part's in the world, ``[x, y, z, rx, ry, rz]``.
TAGS = [
    [-0.09, 0.07, 0.0, 0.0, 0.0, 0.0],
    [0.0, 0.07, 0.0, 0.0, 0.0, 0.0],
    [0.09, 0.07, 0.0, 0.0, 0.0, 0.0],
    [-0.09, -0.07, 0.0, 0.0, 0.0, 0.0],
    [0.0, -0.07, 0.0, 0.0, 0.0, 0.0],
    [0.09, -0.07, 0.0, 0.0, 0.0, 0.0],
]
POSE = [0.575, -0.275, 0.35, 0.0, 0.0, 0.4]

#: That target as a file's text, with a taught goal file.
PART = (
    '[target]\nfamily = "tag36h11"\nids = [10, 11, 12, 13, 14, 15]\nsize = 0.045\ntags = [\n'
    + "".join(f"  {t},\n" for t in TAGS)
    + f']\npose = {POSE}\ntaught = "goal.toml"\n'
)
