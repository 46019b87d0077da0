"""What the host and the drives share: the CAN protocol and the laws both sides must agree on.

``armreg.dbc`` is the single source of truth for every frame; :mod:`dbc.protocol` is the codec
compiled from it. :mod:`dbc.drive_law` is the drive's control law (the meaning of the gains the
host downloads), :mod:`dbc.joint_equation` the joint model the host identifies,
:mod:`dbc.mcap_log` the log conventions of both sides, :mod:`dbc.files` how both read the files
a user names. Neither side's package is imported here: the host (``armreg_embedded``) and the
simulated drives (``firmware_sim``) import this.
"""
