# Gaussian noise of 1 mm std on the encoder for 0.2 s from t = 3 s. Expected: estimator_disagreement
# (a sample > 1 mm from the prediction) within a few periods, zero command.
faults:
  - {at_s: 3.0, fault: encoder_noise, std_m: 0.001, duration_s: 0.2}
