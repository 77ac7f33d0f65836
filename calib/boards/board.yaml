# calibration board; lengths in metres (see docs/boards.md)
type: charuco
squares: [5, 7]
square_length: 0.04
marker_length: 0.028
dictionary: DICT_4X4_50
legacy_pattern: false
