//! The README's API example: the shipped student on one of the examples.
//!     cargo run --release --example predict
use egopm::{io::frames::decode_pair, pipeline::{Pipeline, Request}};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let read = |p: &str| std::fs::read(p);
    let pipeline = Pipeline::from_bytes(&read("assets/student/stage1.safetensors")?, &read("assets/tokenizer.json")?,
                                        Some(&read("assets/student/stage2.safetensors")?))?;
    let (a, b) = (read("assets/examples/push-t0.png")?, read("assets/examples/push-t1.png")?);
    let [prev, last] = decode_pair((&a, "push-t0.png"), (&b, "push-t1.png"), pipeline.resolution())?;
    let boxes = [vec![[0.4989, 0.4456, 0.5957, 0.5816]], vec![[0.5151, 0.457, 0.6116, 0.5885]]];
    let req = Request::new([&prev.rgb, &last.rgb], Some(boxes), "push the puck to the goal", 0);
    let out = pipeline.predict(&req, |frame, step, _rgb| Ok(println!("frame {frame}, step {step}")))?;
    for s in &out.prediction.states {
        println!("{:?} {:?} {}", s.boxes, s.robot_state, s.narration);
    }
    // out.frames: Some([t2, t3]) with Stage II, each out.size × out.size × 3 RGB bytes
    Ok(())
}
