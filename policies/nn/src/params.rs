//! Trainable parameters behind candle's [`VarBuilder`], so networks are written as candle-
//! transformers' are (`X::new(&cfg, vb)`, weights by name through `vb.pp("down_blocks")`) and
//! safetensors checkpoints load by name. Candle's own `VarMap` draws its initial values from an
//! unseeded generator on the CPU; [`VarStore`] draws them from h2r's seeded [`Rng`], in the order
//! the network asks for them, so the same seed gives the same network bit for bit.

use std::sync::{Arc, Mutex};

use candle_core::{bail, DType, Device, Result, Shape, Tensor, Var};
use candle_nn::init::{FanInOut, NormalOrUniform};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder};

use crate::layers::Rng;

#[derive(Debug)]
struct Inner {
    vars: Vec<(String, Var)>,
    rng: Rng,
    /// Which parameters train; the others reach the network detached (no gradient flows to them).
    trainable: Option<fn(&str) -> bool>,
}

/// Named trainable parameters, created on first request from one seed (see the module docs).
#[derive(Clone, Debug)]
pub struct VarStore {
    inner: Arc<Mutex<Inner>>,
    device: Device,
}

impl VarStore {
    #[must_use]
    pub fn new(seed: u64, device: &Device) -> Self {
        Self {
            inner: Arc::new(Mutex::new(Inner { vars: Vec::new(), rng: Rng::new(seed), trainable: None })),
            device: device.clone(),
        }
    }

    /// A builder (f32) whose requests create parameters here.
    #[must_use]
    pub fn var_builder(&self) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(self.clone()), DType::F32, self.device.clone())
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Freezes every parameter whose name fails `trainable`: networks built after this call get
    /// those parameters detached, so backpropagation neither reaches nor computes their gradients
    /// (loading a checkpoint still sets them: a detached tensor shares its parameter's storage).
    pub fn set_trainable(&self, trainable: fn(&str) -> bool) {
        self.lock().trainable = Some(trainable);
    }

    /// The parameters that train, in creation order (what the optimiser takes).
    #[must_use]
    pub fn trainable_vars(&self) -> Vec<Var> {
        let inner = self.lock();
        inner.vars.iter().filter(|(n, _)| inner.trainable.is_none_or(|f| f(n))).map(|(_, v)| v.clone()).collect()
    }

    /// All parameters, in creation order (what the optimiser takes).
    #[must_use]
    pub fn vars(&self) -> Vec<Var> {
        self.lock().vars.iter().map(|(_, v)| v.clone()).collect()
    }

    /// (name, parameter), in creation order.
    #[must_use]
    pub fn named(&self) -> Vec<(String, Var)> {
        self.lock().vars.clone()
    }

    /// Total number of scalar parameters.
    #[must_use]
    pub fn count(&self) -> usize {
        self.lock().vars.iter().map(|(_, v)| v.elem_count()).sum()
    }

    /// Writes all parameters to a safetensors file, by name.
    pub fn save(&self, path: &std::path::Path) -> Result<()> {
        let map: std::collections::HashMap<String, Tensor> =
            self.lock().vars.iter().map(|(n, v)| (n.clone(), v.as_tensor().clone())).collect();
        candle_core::safetensors::save(&map, path)
    }

    /// Writes all parameters to a safetensors file, by name, converted to `dtype` (an f16 export).
    pub fn save_as(&self, path: &std::path::Path, dtype: DType) -> Result<()> {
        self.save_selected(path, dtype, |_| true)
    }

    /// Writes the parameters whose names pass `select` to a safetensors file, converted to `dtype`.
    pub fn save_selected(&self, path: &std::path::Path, dtype: DType, select: impl Fn(&str) -> bool) -> Result<()> {
        let map = self
            .lock()
            .vars
            .iter()
            .filter(|(n, _)| select(n))
            .map(|(n, v)| Ok((n.clone(), v.as_tensor().to_dtype(dtype)?)))
            .collect::<Result<std::collections::HashMap<String, Tensor>>>()?;
        candle_core::safetensors::save(&map, path)
    }

    /// Sets every parameter from the tensor of the same name in a safetensors file: each must be
    /// there with the parameter's shape (its dtype is converted).
    pub fn load(&self, path: &std::path::Path) -> Result<()> {
        self.load_matching(path, |_| true).map(|_| ())
    }

    /// Sets the parameters named `prefix` + a name of the file (for those passing `select`) from
    /// that file's tensor (a network's part saved on its own, e.g. diffusers' UNet file into
    /// `reference_unet.`); each selected parameter under `prefix` must be in the file with its
    /// shape. Returns the file's tensors that no parameter took, sorted.
    pub fn load_prefixed(
        &self,
        path: &std::path::Path,
        prefix: &str,
        select: impl Fn(&str) -> bool,
    ) -> Result<Vec<String>> {
        let file = candle_core::safetensors::load(path, &self.device)?;
        self.set_prefixed(&file, &path.display().to_string(), prefix, select)
    }

    /// [`Self::load_prefixed`] from tensors already read (`source` names them in errors: a file).
    pub fn set_prefixed(
        &self,
        file: &std::collections::HashMap<String, Tensor>,
        source: &str,
        prefix: &str,
        select: impl Fn(&str) -> bool,
    ) -> Result<Vec<String>> {
        let inner = self.lock();
        let mut used = std::collections::HashSet::new();
        for (name, var) in inner.vars.iter().filter(|(n, _)| select(n)) {
            let Some(local) = name.strip_prefix(prefix) else { continue };
            used.insert(local.to_string());
            let Some(t) = file.get(local) else { bail!("{source}: no tensor `{local}` (for `{name}`)") };
            if t.dims() != var.dims() {
                bail!("{source}: `{local}` has shape {:?}, the network's `{name}` is {:?}", t.dims(), var.dims());
            }
            var.set(&t.to_dtype(var.dtype())?.to_device(var.device())?)?;
        }
        let mut unused: Vec<String> = file.keys().filter(|k| !used.contains(k.as_str())).cloned().collect();
        unused.sort();
        Ok(unused)
    }

    /// Sets the parameters whose names pass `select` from the tensors of the same name in a
    /// safetensors file (each must be there with the parameter's shape; dtypes are converted),
    /// and returns the names of the file's tensors that no selected parameter took, sorted.
    pub fn load_matching(&self, path: &std::path::Path, select: impl Fn(&str) -> bool) -> Result<Vec<String>> {
        let file = candle_core::safetensors::load(path, &self.device)?;
        let inner = self.lock();
        let mut used = std::collections::HashSet::new();
        for (name, var) in inner.vars.iter().filter(|(n, _)| select(n)) {
            used.insert(name.as_str());
            let Some(t) = file.get(name) else { bail!("{}: no tensor `{name}`", path.display()) };
            if t.dims() != var.dims() {
                bail!("{}: `{name}` has shape {:?}, the network's is {:?}", path.display(), t.dims(), var.dims());
            }
            var.set(&t.to_dtype(var.dtype())?)?;
        }
        let mut unused: Vec<String> = file.keys().filter(|k| !used.contains(k.as_str())).cloned().collect();
        unused.sort();
        Ok(unused)
    }
}

fn draw(rng: &mut Rng, shape: &Shape, init: Init, dtype: DType, device: &Device) -> Result<Tensor> {
    let n = shape.elem_count();
    let uniform = |rng: &mut Rng, lo: f64, up: f64| -> Vec<f32> {
        (0..n).map(|_| (lo + (up - lo) * rng.unit()) as f32).collect()
    };
    let normal = |rng: &mut Rng, mean: f64, std: f64| -> Vec<f32> {
        (0..n).map(|_| (mean + std * rng.normal()) as f32).collect()
    };
    let values = match init {
        Init::Const(c) => vec![c as f32; n],
        Init::Uniform { lo, up } => uniform(rng, lo, up),
        Init::Randn { mean, stdev } => normal(rng, mean, stdev),
        Init::Kaiming { dist, fan, non_linearity } => {
            let fan = match fan {
                FanInOut::FanIn | FanInOut::FanOut => fan.for_shape(shape),
            };
            let std = non_linearity.gain() / (fan as f64).sqrt();
            match dist {
                NormalOrUniform::Uniform => uniform(rng, -(3f64.sqrt()) * std, 3f64.sqrt() * std),
                NormalOrUniform::Normal => normal(rng, 0.0, std),
            }
        }
    };
    Tensor::from_vec(values, shape.clone(), device)?.to_dtype(dtype)
}

/// The tensor a network gets for a parameter: the parameter itself, or detached when frozen.
fn expose(v: &Var, trainable: Option<fn(&str) -> bool>, name: &str) -> Tensor {
    match trainable {
        Some(f) if !f(name) => v.as_tensor().detach(),
        _ => v.as_tensor().clone(),
    }
}

impl SimpleBackend for VarStore {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let mut inner = self.lock();
        if let Some((_, v)) = inner.vars.iter().find(|(n, _)| n == name) {
            if v.shape() != &s {
                bail!("parameter `{name}` is requested as {s:?} but was created as {:?}", v.shape());
            }
            return Ok(expose(v, inner.trainable, name));
        }
        let t = draw(&mut inner.rng, &s, h, dtype, dev)?;
        let v = Var::from_tensor(&t)?;
        let t = expose(&v, inner.trainable, name);
        inner.vars.push((name.to_string(), v));
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        match self.lock().vars.iter().find(|(n, _)| n == name) {
            Some((_, v)) => Ok(v.as_tensor().clone()),
            None => bail!("no parameter `{name}`"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.lock().vars.iter().any(|(n, _)| n == name)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_parameters_by_name_and_checkpoints_load_by_name() {
        let dev = Device::Cpu;
        let make = |seed| {
            let vs = VarStore::new(seed, &dev);
            let vb = vs.var_builder();
            vb.pp("a").get_with_hints((3, 4), "weight", Init::Uniform { lo: -0.5, up: 0.5 }).unwrap();
            vb.pp("a").get_with_hints(4, "bias", Init::Const(0.25)).unwrap();
            vs
        };
        let (a, b, c) = (make(1), make(1), make(2));
        let vals = |vs: &VarStore| -> Vec<Vec<f32>> {
            vs.vars().iter().map(|v| v.as_tensor().flatten_all().unwrap().to_vec1().unwrap()).collect()
        };
        assert_eq!(vals(&a), vals(&b));
        assert_ne!(vals(&a), vals(&c));
        let names: Vec<String> = a.named().into_iter().map(|(n, _)| n).collect();
        assert_eq!(names, ["a.weight", "a.bias"]);
        assert_eq!(a.count(), 16);
        assert!(vals(&a)[0].iter().all(|v| (-0.5..0.5).contains(v)));
        assert_eq!(vals(&a)[1], vec![0.25; 4]);
        // A second request returns the same tensor; another shape is an error.
        let vb = a.var_builder();
        assert_eq!(vb.pp("a").get((3, 4), "weight").unwrap().to_vec2::<f32>().unwrap().len(), 3);
        assert!(vb.pp("a").get((4, 3), "weight").is_err());
        // Save a, load into c: c now equals a.
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("w.safetensors");
        a.save(&p).unwrap();
        c.load(&p).unwrap();
        assert_eq!(vals(&a), vals(&c));
        let other = VarStore::new(0, &dev);
        other.var_builder().get_with_hints(7, "missing", Init::Const(0.0)).unwrap();
        assert!(other.load(&p).unwrap_err().to_string().contains("no tensor `missing`"));
    }
}
