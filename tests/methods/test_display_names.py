"""Every method has one display name, used by every table, figure and the console."""

from ualpr.methods import display_name, method_class, method_names


def test_every_registered_method_has_its_own_display_name():
    shown = {name: display_name(name) for name in method_names()
             if method_class(name).__module__.startswith("ualpr.methods.")}  # not tests' toys
    assert len(set(shown.values())) == len(shown), shown
    assert all(method_class(name).title for name in shown), "a method without a title"
    assert shown["ensemble"] == "Ensemble" and shown["standard+zscore"] == "Standard + z-score"


def test_verified_rows_and_unknown_names():
    assert display_name("scancontext+verify") == "Scan Context + verification"
    assert display_name("my_method") == "my_method"  # not registered: shown as it is
