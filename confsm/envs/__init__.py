"""The environments a learner explores: the HAL robot (`hal`), the simulator without the HAL (`direct`), the
numpy planar arm (`planar`), the state readers over the robot port both robots implement (`state`) and the
camera's marker detection they share (`vision`). They build on `confsm.core` and the drivers; nothing here
knows about run folders or evaluation."""
