"""Networks apart from how they are trained or embedded: one intermediate description (`description`,
with the activations of `activations`), readers into it (`onnx_reader`, `torch_reader`), writers out of
it (`onnx_writer`, `omlt_writer`) and one evaluator per algebra (`torch_eval`, `casadi_eval`; the Pyomo
form is what `omlt_writer` writes). Imports no component: surrogates and embeddings build on it."""
