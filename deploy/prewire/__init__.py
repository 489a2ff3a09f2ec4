"""A ``VarWire`` read in the pre-management phase (a Var's value before any post-management
write, such as Lava's ``io.reset.Reset``): Process and ProcessModel."""
