"""flatfield.fields: vector fields, their exact flow derivatives, and what they demand of a quadrotor.

Public API::

    fields.from_spec(spec) -> Field          # validate a JSON-ready spec
    Field.flow(points, order=4)              # [v, a, jerk, snap] along the flow
    Field.to_spec()                          # round-trips through from_spec
    fields.flatness.endogenous(derivs, yaw, mass, inertia, g)
    fields.certify(field, region, limits)    # worst demands and max speed scale
"""
from fields import flatness
from fields.certification import Box, Certificate, Limits, certify
from fields.field import Field, from_spec
from fields.spec import SpecError

__all__ = ["Field", "from_spec", "SpecError", "certify", "Limits", "Box", "Certificate",
           "flatness"]
