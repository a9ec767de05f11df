"""flatfield.fields: vector fields, their exact flow derivatives, and what they demand of a quadrotor."""
