"""peterfmu: the analytic model of the PETER rototranslational torsion pendulum as FMI components.

Main entry points: :func:`peterfmu.model.assemble` (the linearized model),
:func:`peterfmu.modes.normal_modes` (eigenfrequencies and mode shapes),
:func:`peterfmu.build.build_fmus` (the FMUs) and the ``peterfmu`` command.
"""
__version__ = "0.1.0"
