"""System identification: the identified model as data and the ARMAX fit by prediction-error minimisation."""
