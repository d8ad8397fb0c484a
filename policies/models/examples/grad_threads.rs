use candle_core::Device;
use h2r_models::vpm::{zeros_batch, Vpm, VpmConfig};
use h2r_nn::{Rng, TensorRng, VarStore};
fn main() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    let cfg = VpmConfig::tiny();
    let vs = VarStore::new(11, &dev);
    let vpm = Vpm::new(&cfg, true, vs.var_builder())?;
    let mut b = zeros_batch(&cfg, 2, 4, &dev)?;
    let mut r = Rng::new(4);
    b.reference = (r.randn(b.reference.dims(), &dev)? .affine(0.1, 0.5))?;
    b.human = (r.randn(b.human.dims(), &dev)? .affine(0.1, 0.5))?;
    b.human_first = (r.randn(b.human_first.dims(), &dev)? .affine(0.1, 0.5))?;
    b.target = (r.randn(b.target.dims(), &dev)? .affine(0.1, 0.5))?;
    let hh = |v: &candle_core::Tensor| { let x: Vec<f32> = v.flatten_all().unwrap().to_vec1().unwrap(); x.iter().fold(0u64, |h, x| h.wrapping_mul(31).wrapping_add(x.to_bits() as u64)) };
    let r = vpm.reference(&b.reference)?;
    for (i, t) in r.bank.iter().enumerate() { println!("bank {i} {:x}", hh(t)); }
    println!("ctx {:x}", hh(&r.context));
    let beh = vpm.behavior(&b.human, &b.human_first, 4)?;
    println!("beh {:x}", hh(&beh));
    let z = vpm.noise(8, &mut Rng::new(5), &dev)?;
    let ts = vec![500f32; 8];
    let o = vpm.denoise(&z, &ts, &r, &beh, 4, h2r_models::unet::Stop::Output)?;
    for (i, t) in o.up_features.iter().enumerate() { println!("up {i} {:x}", hh(t)); }
    println!("out {:x}", hh(o.output.as_ref().unwrap()));
    let loss = vpm.loss(&b, &mut Rng::new(3))?;
    let g = loss.backward()?;
    for (n, v) in vs.named() {
        let x: Vec<f32> = g.get(v.as_tensor()).map(|t| t.flatten_all().and_then(|t| t.to_vec1())).transpose()?.unwrap_or_default();
        println!("{n} {:x}", x.iter().fold(0u64, |h, x| h.wrapping_mul(31).wrapping_add(x.to_bits() as u64)));
    }
    Ok(())
}
