# @package model.stage3d.lifting
# Instance-to-channel assignment: deterministic semantic channels (bottom-up lifting; bu, bu_3d, buol)
assignment: semantic
