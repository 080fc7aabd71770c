from moedrive.control.pid import PID, Control, PIDController, PIDControllerConfig

__all__ = ["PID", "Control", "PIDController", "PIDControllerConfig"]
