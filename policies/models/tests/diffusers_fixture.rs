//! The UNet in diffusers' layout loads a `UNet2DConditionModel` that diffusers itself saved
//! (`tests/fixtures/make_diffusers_fixture.py`): every key of the file is used, none of ours is
//! missing, and the forward pass matches diffusers' on the saved inputs.

use candle_core::Device;
use h2r_models::blocks::Bank;
use h2r_models::unet::{Stop, UNet, UNetConfig, UNetInput};
use h2r_nn::{Kernels, VarStore};

fn fixture(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)
}

/// The tiny config of the fixture script, in our terms.
fn tiny_sd_config() -> UNetConfig {
    UNetConfig {
        in_channels: 4,
        out_channels: 4,
        block_out_channels: vec![32, 64],
        layers_per_block: 1,
        attention: vec![true, false],
        heads: vec![2, 2],
        cross_attention_dim: 32,
        norm_groups: 8,
        ff_mult: 4,
        temporal: None,
    }
}

#[test]
#[allow(clippy::unwrap_used)]
fn diffusers_unet_loads_by_name_with_every_key_used_and_matches_its_forward() {
    let dev = Device::Cpu;
    let vs = VarStore::new(0, &dev);
    let unet = UNet::new(&tiny_sd_config(), Kernels::Fast, vs.var_builder()).unwrap();
    let file = fixture("tiny_unet/diffusion_pytorch_model.safetensors");
    // `load_matching` fails on any parameter of ours the file lacks, and returns the file's unused keys.
    let unused = vs.load_matching(&file, |_| true).unwrap();
    assert!(unused.is_empty(), "keys of the diffusers file that the network does not use: {unused:?}");
    let n_file = candle_core::safetensors::load(&file, &dev).unwrap().len();
    assert_eq!(vs.named().len(), n_file, "one parameter per key");

    let io = candle_core::safetensors::load(fixture("tiny_unet/io.safetensors"), &dev).unwrap();
    let t: Vec<f32> = io["timestep"].to_vec1().unwrap();
    let inp = UNetInput { timesteps: &t, context: &io["context"], added: None, frames: 1 };
    let out = unet.forward(&io["sample"], &inp, &mut Bank::Off, Stop::Output).unwrap().output.unwrap();
    let want = &io["output"];
    let err = (out - want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    let scale = want.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    eprintln!("max |ours - diffusers| = {err:.2e} (output scale {scale:.2e})");
    assert!(err < 1e-4 * scale.max(1.0), "forward differs from diffusers' by {err} (scale {scale})");
}

#[test]
#[allow(clippy::unwrap_used)]
fn a_missing_key_is_named() {
    let dev = Device::Cpu;
    let vs = VarStore::new(0, &dev);
    let mut cfg = tiny_sd_config();
    cfg.layers_per_block = 2; // needs resnets.1, which the file does not have
    UNet::new(&cfg, Kernels::Fast, vs.var_builder()).unwrap();
    let e = vs.load_matching(&fixture("tiny_unet/diffusion_pytorch_model.safetensors"), |_| true).unwrap_err();
    assert!(e.to_string().contains("no tensor `down_blocks.0.resnets.1."), "{e}");
}
