"""One screen per view: the main console, and the modal forms of the operator's actions."""

from .forms import ConfirmScreen, EditScreen, FieldsScreen, SubmitScreen
from .main import MainScreen

__all__ = ["ConfirmScreen", "EditScreen", "FieldsScreen", "MainScreen", "SubmitScreen"]
