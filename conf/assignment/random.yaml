# @package model.stage3d.lifting
# Instance-to-channel assignment: random instance channels (top-down lifting; td_pd)
assignment: random
