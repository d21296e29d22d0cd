# Gaussian noise of 2 bar std on both transducers for 1 s from t = 3 s.
faults:
  - {at_s: 3.0, fault: pressure_noise, std_Pa: 2.0e5, duration_s: 1.0}
