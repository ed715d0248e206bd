"""SemanticKITTI class ids used by the simulator (lower 16 bits of a ``.label`` value).

The upper 16 bits hold an instance id for vehicles (0 for stuff classes), as in SemanticKITTI.
"""

UNLABELED = 0
CAR = 10
ROAD = 40
SIDEWALK = 48
BUILDING = 50
FENCE = 51
LANE_MARKING = 60
VEGETATION = 70
TRUNK = 71
TERRAIN = 72
POLE = 80
TRAFFIC_SIGN = 81
MOVING_CAR = 252
MOVING_PERSON = 254

GROUND_CLASSES = frozenset({ROAD, SIDEWALK, LANE_MARKING, TERRAIN})
"""Classes a ground segmentation should call ground (road, sidewalk, lane marking, terrain)."""

NAMES = {
    UNLABELED: "unlabeled",
    CAR: "car",
    ROAD: "road",
    SIDEWALK: "sidewalk",
    BUILDING: "building",
    FENCE: "fence",
    LANE_MARKING: "lane-marking",
    VEGETATION: "vegetation",
    TRUNK: "trunk",
    TERRAIN: "terrain",
    POLE: "pole",
    TRAFFIC_SIGN: "traffic-sign",
    MOVING_CAR: "moving-car",
    MOVING_PERSON: "moving-person",
}
