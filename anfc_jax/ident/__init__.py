"""System identification of the two-inertia servo from recorded data (issue 16).

    excite     a torque excitation designed from a preset's model (``anfc excite``)
    record     an open-loop experiment on a simulated servo (``anfc simulate --torque-file``)
    data       recordings: read (CSV, CSV.gz, NPZ), check (column and row of a defect), write
    model      the fit's model: the project's RK4 plant on multiple-shooting segments, bounded log parameters
    gn         Gauss-Newton / Levenberg-Marquardt with the segments' states eliminated (Schur complement)
    fit        the stages (Adam, LM, L-BFGS), standard errors, flags, held-out prediction
    report     identified.toml, report.json, fit.png
    cli        ``anfc excite``, ``anfc identify``

docs/identify.md explains the method and what the fit recovers.
"""
