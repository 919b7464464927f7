"""Monte Carlo consistency study (EKF, FEJ-EKF, SAM): same as ``jaxsam consistency``."""

from jaxsam.experiments.consistency import main

if __name__ == "__main__":
    raise SystemExit(main())
