"""Reading the project's YAML files (scenarios, sweeps, formations)."""

import re

import yaml


class NumberLoader(yaml.SafeLoader):
    """PyYAML (YAML 1.1) reads `5.0e4` and `1e-3` as strings; our files
    hold numbers: floats in exponent form without a sign or a dot
    resolve as floats too."""


NumberLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)
                   (?:[eE][-+]?[0-9]+)$""", re.X),
    list("-+0123456789."))


def read_yaml(path, error):
    """The document in the YAML file `path`; raises `error` (a ValueError
    subclass) with one line when it cannot be read or parsed."""
    try:
        with open(path) as f:
            return yaml.load(f, Loader=NumberLoader)
    except OSError as failure:
        raise error(f"cannot read {str(path)!r}: {failure.strerror}") \
            from None
    except yaml.YAMLError as failure:
        raise error(f"{path}: not valid YAML "
                    f"({str(failure).splitlines()[0]})") from None
