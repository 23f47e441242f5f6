"""Pure maths of Anticipation: numpy and scipy only, never bpy.

Skeleton and forward kinematics, role mapping, body model (COM), contacts and support polygon,
and later the threat, rules, IK, balance, synthesis and timing of Metoyer, Zordan et al.
"""
