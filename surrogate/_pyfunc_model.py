"""The file MLflow logs as the surrogate's model code ("models from code"): it names the model class."""

import mlflow.models

from surrogate.pyfunc import SurrogateModel

mlflow.models.set_model(SurrogateModel())
