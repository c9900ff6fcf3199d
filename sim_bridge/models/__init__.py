"""MuJoCo models of James and iCub, built at run time."""
