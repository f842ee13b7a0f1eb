# @package model.stage3d.lifting
# Instance-to-channel assignment: category instance channels (top-down lifting; td_pd)
assignment: category
