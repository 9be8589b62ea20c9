"""Semantic class ids (uint8): the five classes of the multi-modal auto-encoder paper plus none."""

SKY = 0
GROUND = 1
BUILDING = 2
VEGETATION = 3
OBJECT = 4
UNKNOWN = 255

CLASS_NAMES: dict[int, str] = {
    SKY: "sky/none",
    GROUND: "ground",
    BUILDING: "building",
    VEGETATION: "vegetation",
    OBJECT: "object",
    UNKNOWN: "unknown",
}

# RGB colours for legends and contact sheets.
CLASS_COLOURS: dict[int, tuple[int, int, int]] = {
    SKY: (135, 190, 235),
    GROUND: (128, 64, 128),
    BUILDING: (220, 120, 60),
    VEGETATION: (60, 160, 60),
    OBJECT: (230, 210, 40),
    UNKNOWN: (0, 0, 0),
}
