"""The words an expression is counted by: the heuristic features' spatial and attribute words, and
the embedded tiny model's vocabulary (which must hold every word a feature counts)."""

SPATIAL_WORDS = sorted(
    "left right middle center centre far top bottom front behind back near nearest closest next beside "
    "above below under between leftmost rightmost side corner upper lower first second third farthest "
    "furthest across along".split()
)
ATTRIBUTE_WORDS = sorted(
    "red blue white black green yellow gray grey brown orange pink purple silver dark bright light small "
    "big large largest smallest biggest tall short long occluded truncated partially hidden striped "
    "parked moving standing sitting walking wooden metal old young empty open closed".split()
)
