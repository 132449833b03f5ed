"""What the station and the SITL plant share on the wire, importable by both.

A leaf package: its modules import the standard library and third-party packages only, nothing
else of this project, so that ``plant_sim`` can use them without depending on the station.
"""
