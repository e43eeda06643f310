"""The validation suite, runnable without the CLI: python validation/run_validation.py [--quick].

Same as `peterfmu validate`: builds the FMUs into build/, runs every case through fmpy, writes
validation/report/report.md with its figures, exits 1 if a case fails its tolerance.
"""
import sys

from peterfmu.cli import main

if __name__ == "__main__":
    sys.exit(main(["validate", *sys.argv[1:]]))
