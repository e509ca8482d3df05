//! One ONNX model with a named contract: the session is built once; each run binds the
//! caller's input slices without copying (`TensorRef`) and copies each output into the
//! caller's buffer (ONNX Runtime's arena reuses its own output memory between runs).

use std::path::{Path, PathBuf};

use ort::session::Session;
use ort::value::TensorRef;

use crate::runtime::{NnError, Runtime};

/// A loaded model and the names it was checked against.
pub struct Model {
    name: String,
    path: PathBuf,
    session: Session,
}

impl std::fmt::Debug for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Model")
            .field("name", &self.name)
            .field("path", &self.path)
            .finish()
    }
}

/// An input: name, shape, data (row-major).
pub struct Input<'a> {
    pub name: &'static str,
    pub shape: [usize; 4],
    pub data: &'a [f32],
}

impl Model {
    /// Loads `path` and checks that its inputs and outputs are exactly `inputs` and
    /// `outputs` (names, in order), all float tensors of rank 4.
    pub fn load(rt: &Runtime, name: &str, path: &Path, inputs: &[&str], outputs: &[&str]) -> Result<Model, NnError> {
        Self::load_any(rt, name, path, &[inputs], &[outputs]).map(|(m, _)| m)
    }

    /// [`Model::load`] for a model that may have any one of several contracts (`inputs_any`
    /// and `outputs_any`, each a list of names in order): the model and the indices of the
    /// input and the output contract it has.
    pub fn load_any(
        rt: &Runtime,
        name: &str,
        path: &Path,
        inputs_any: &[&[&str]],
        outputs_any: &[&[&str]],
    ) -> Result<(Model, (usize, usize)), NnError> {
        let session = rt.session(path)?;
        let contract = |m: String| NnError::Contract {
            path: path.to_path_buf(),
            message: m,
        };
        let got_in: Vec<&str> = session.inputs().iter().map(|o| o.name()).collect();
        let got_out: Vec<&str> = session.outputs().iter().map(|o| o.name()).collect();
        let Some(which) = inputs_any.iter().position(|want| got_in == *want) else {
            let want: Vec<String> = inputs_any.iter().map(|w| format!("{w:?}")).collect();
            return Err(contract(format!(
                "inputs are {got_in:?}, expected {}",
                want.join(" or ")
            )));
        };
        let Some(which_out) = outputs_any.iter().position(|want| got_out == *want) else {
            let want: Vec<String> = outputs_any.iter().map(|w| format!("{w:?}")).collect();
            return Err(contract(format!(
                "outputs are {got_out:?}, expected {}",
                want.join(" or ")
            )));
        };
        for o in session.inputs().iter().chain(session.outputs()) {
            match o.dtype() {
                ort::value::ValueType::Tensor { ty, shape, .. } => {
                    if *ty != ort::value::TensorElementType::Float32 || shape.len() != 4 {
                        return Err(contract(format!(
                            "{} is a {ty:?} tensor of rank {}, expected float32 of rank 4",
                            o.name(),
                            shape.len()
                        )));
                    }
                }
                other => return Err(contract(format!("{} is {other:?}, expected a tensor", o.name()))),
            }
        }
        Ok((
            Model {
                name: name.to_string(),
                path: path.to_path_buf(),
                session,
            },
            (which, which_out),
        ))
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Runs the model; output `k` must have shape `outputs[k].0` and is copied into
    /// `outputs[k].1`.
    pub fn run(&mut self, inputs: &[Input<'_>], outputs: &mut [([usize; 4], &mut [f32])]) -> Result<(), NnError> {
        let shapes: Vec<[usize; 4]> = outputs.iter().map(|o| o.0).collect();
        if let Some((shape, dst)) = outputs.iter().find(|(s, d)| s.iter().product::<usize>() != d.len()) {
            return Err(NnError::Run {
                model: self.name.clone(),
                message: format!("a buffer of {} values for an output of shape {shape:?}", dst.len()),
            });
        }
        self.run_with(inputs, &shapes, |data| {
            for (o, d) in outputs.iter_mut().zip(data) {
                o.1.copy_from_slice(d);
            }
        })
    }

    /// Runs the model and hands its outputs (output `k` must have shape `shapes[k]`) to
    /// `take` while ONNX Runtime still holds them, so the caller reads them once, straight
    /// into where the result belongs.
    pub fn run_with(
        &mut self,
        inputs: &[Input<'_>],
        shapes: &[[usize; 4]],
        take: impl FnOnce(&[&[f32]]),
    ) -> Result<(), NnError> {
        let run_err = |m: String| NnError::Run {
            model: self.name.clone(),
            message: m,
        };
        let mut values = Vec::with_capacity(inputs.len());
        for i in inputs {
            if i.shape.iter().product::<usize>() != i.data.len() {
                return Err(run_err(format!(
                    "input {} has {} values for shape {:?}",
                    i.name,
                    i.data.len(),
                    i.shape
                )));
            }
            let t = TensorRef::from_array_view((i.shape, i.data))
                .map_err(|e| run_err(format!("binding {}: {e}", i.name)))?;
            values.push((i.name, t));
        }
        let result = self.session.run(values).map_err(|e| NnError::Run {
            model: self.name.clone(),
            message: e.to_string(),
        })?;
        let mut outs: Vec<&[f32]> = Vec::with_capacity(shapes.len());
        for (k, shape) in shapes.iter().enumerate() {
            let (got_shape, data) = result[k].try_extract_tensor::<f32>().map_err(|e| NnError::Run {
                model: self.name.clone(),
                message: format!("output {k}: {e}"),
            })?;
            let got: Vec<usize> = got_shape.iter().map(|&d| d.max(0) as usize).collect();
            if got != shape.as_slice() || data.len() != shape.iter().product::<usize>() {
                return Err(NnError::Run {
                    model: self.name.clone(),
                    message: format!("output {k} has shape {got:?}, expected {shape:?}"),
                });
            }
            outs.push(data);
        }
        take(&outs);
        Ok(())
    }
}
