// matmap from C++, using only the generated code of protos/matmap/v1: GetModelInfo, Segment,
// and a small mapping session (create, integrate a brick wall 1 m ahead, stream three frames of
// which one is refused, GetSession's map bounds, query, close).
// Usage: matmap_example HOST:PORT ; prints one JSON object with what it saw (the same fields
// as tests/node/client.js), exits 1 with the gRPC status on a failed call.
#include <grpcpp/grpcpp.h>

#include <chrono>
#include <cstdint>
#include <iostream>
#include <random>
#include <set>
#include <sstream>
#include <string>

#include "matmap/v1/mapping.grpc.pb.h"
#include "matmap/v1/segmentation.grpc.pb.h"

namespace v1 = matmap::v1;

namespace {

constexpr int kWidth = 80;
constexpr int kHeight = 60;

// Every call gets its own deadline: a server that does not answer must not hang a robot.
void Prepare(grpc::ClientContext* context, const std::string& session_id = "") {
  context->set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(20));
  if (!session_id.empty()) context->AddMetadata("x-matmap-session", session_id);  // balancer key
}

void Check(const grpc::Status& status, const char* what) {
  if (!status.ok()) {
    std::cerr << what << " failed: " << status.error_code() << " " << status.error_message() << "\n";
    std::exit(1);
  }
}

v1::Image SolidRgb(uint32_t r, uint32_t g, uint32_t b) {
  v1::Image image;
  image.set_width(kWidth);
  image.set_height(kHeight);
  image.set_encoding(v1::ENCODING_RGB8);
  std::string data(kWidth * kHeight * 3, '\0');
  for (int i = 0; i < kWidth * kHeight; ++i) {
    data[3 * i] = static_cast<char>(r);
    data[3 * i + 1] = static_cast<char>(g);
    data[3 * i + 2] = static_cast<char>(b);
  }
  image.set_data(data);
  return image;
}

// A brick-coloured wall 1 m in front of the camera at the world origin; depth_scale 0 is a
// client mistake the server must refuse for this frame only.
v1::IntegrateFrameRequest WallFrame(const std::string& session_id, double depth_scale, uint64_t sequence,
                                    const v1::Color& brick) {
  v1::IntegrateFrameRequest request;
  request.set_session_id(session_id);
  // camera_to_world, row-major 4x4: the identity puts the camera at the world origin.
  for (int i = 0; i < 16; ++i) request.mutable_camera_to_world()->add_matrix(i % 5 == 0 ? 1.0 : 0.0);
  auto* frame = request.mutable_frame();
  frame->set_sequence(sequence);
  frame->set_frame_id("camera_color_optical_frame");
  *frame->mutable_color() = SolidRgb(brick.r(), brick.g(), brick.b());
  auto* depth = frame->mutable_depth();
  depth->set_width(kWidth);
  depth->set_height(kHeight);
  depth->set_encoding(v1::ENCODING_DEPTH_16UC1);
  depth->set_depth_scale(depth_scale);  // raw units per metre: 1000 = millimetres
  std::string raw(kWidth * kHeight * 2, '\0');
  for (int i = 0; i < kWidth * kHeight; ++i) {  // 1000 mm, little-endian
    raw[2 * i] = static_cast<char>(1000 & 0xff);
    raw[2 * i + 1] = static_cast<char>(1000 >> 8);
  }
  depth->set_data(raw);
  return request;
}

// 32 lowercase hex digits, as CreateSessionRequest.session_id asks for.
std::string RandomSessionId() {
  std::random_device device;
  std::ostringstream out;
  for (int i = 0; i < 4; ++i) {
    out << std::hex;
    out.width(8);
    out.fill('0');
    out << device();
  }
  return out.str();
}

std::string StatusName(grpc::StatusCode code) {
  switch (code) {
    case grpc::StatusCode::OK: return "OK";
    case grpc::StatusCode::INVALID_ARGUMENT: return "INVALID_ARGUMENT";
    case grpc::StatusCode::NOT_FOUND: return "NOT_FOUND";
    case grpc::StatusCode::FAILED_PRECONDITION: return "FAILED_PRECONDITION";
    case grpc::StatusCode::RESOURCE_EXHAUSTED: return "RESOURCE_EXHAUSTED";
    case grpc::StatusCode::UNAVAILABLE: return "UNAVAILABLE";
    case grpc::StatusCode::INTERNAL: return "INTERNAL";
    default: return "CODE_" + std::to_string(static_cast<int>(code));
  }
}

}  // namespace

int main(int argc, char** argv) {
  if (argc != 2) {
    std::cerr << "usage: matmap_example HOST:PORT\n";
    return 2;
  }
  grpc::ChannelArguments args;
  args.SetMaxReceiveMessageSize(64 << 20);
  args.SetMaxSendMessageSize(64 << 20);
  auto channel = grpc::CreateCustomChannel(argv[1], grpc::InsecureChannelCredentials(), args);
  auto segmentation = v1::Segmentation::NewStub(channel);
  auto mapping = v1::Mapping::NewStub(channel);

  v1::ModelInfo info;
  {
    grpc::ClientContext context;
    Prepare(&context);
    Check(segmentation->GetModelInfo(&context, v1::GetModelInfoRequest(), &info), "GetModelInfo");
  }
  const v1::Color brick = info.palette(0);

  v1::SegmentResponse segmented;
  {
    v1::SegmentRequest request;
    *request.mutable_image() = SolidRgb(brick.r(), brick.g(), brick.b());
    request.set_sequence(5);
    grpc::ClientContext context;
    Prepare(&context);
    Check(segmentation->Segment(&context, request, &segmented), "Segment");
  }
  std::set<int> labels(segmented.labels().data().begin(), segmented.labels().data().end());

  const std::string session_id = RandomSessionId();
  v1::SessionInfo created;
  {
    v1::CreateSessionRequest request;
    request.set_session_id(session_id);
    auto* config = request.mutable_config();
    auto* k = config->mutable_intrinsics();
    k->set_width(kWidth);
    k->set_height(kHeight);
    k->set_fx(70);
    k->set_fy(70);
    k->set_cx(39.5);
    k->set_cy(29.5);
    config->set_voxel_size_m(0.05);
    grpc::ClientContext context;
    Prepare(&context, session_id);
    Check(mapping->CreateSession(&context, request, &created), "CreateSession");
  }

  v1::IntegrateFrameResponse integrated;
  {
    v1::IntegrateFrameRequest request = WallFrame(session_id, 1000.0, 1, brick);
    grpc::ClientContext context;
    Prepare(&context, session_id);
    Check(mapping->IntegrateFrame(&context, request, &integrated), "IntegrateFrame");
  }

  // Per-frame streaming: three frames, the middle one with an impossible depth scale. Each
  // frame gets its own answer; the bad one an error with field violations, and the stream goes on.
  std::ostringstream stream_json;
  {
    grpc::ClientContext context;  // no deadline on a whole stream: a robot streams for hours
    if (!session_id.empty()) context.AddMetadata("x-matmap-session", session_id);
    auto stream = mapping->IntegrateStream(&context);
    const double scales[] = {1000.0, 0.0, 1000.0};
    for (int i = 0; i < 3; ++i) {
      v1::IntegrateStreamRequest request;
      *request.mutable_frame() = WallFrame(session_id, scales[i], 10 + i, brick);
      if (!stream->Write(request)) break;
    }
    stream->WritesDone();
    v1::IntegrateStreamResponse answer;
    stream_json << "[";
    bool first_answer = true;
    while (stream->Read(&answer)) {
      stream_json << (first_answer ? "" : ", ") << "{\"index\": " << answer.index() << ", \"sequence\": "
                  << answer.sequence();
      if (answer.has_error()) {
        stream_json << ", \"error\": \"" << answer.error().code_name() << "\", \"fields\": [";
        for (int f = 0; f < answer.error().field_violations_size(); ++f)
          stream_json << (f ? ", " : "") << "\"" << answer.error().field_violations(f).field() << "\"";
        stream_json << "]";
      } else {
        stream_json << ", \"integrated\": " << (answer.result().integrated() ? "true" : "false")
                    << ", \"frame_id\": \"" << answer.result().frame_id() << "\"";
      }
      stream_json << "}";
      first_answer = false;
    }
    stream_json << "]";
    Check(stream->Finish(), "IntegrateStream");
  }

  v1::GetSessionResponse described;
  {
    v1::GetSessionRequest request;
    request.set_session_id(session_id);
    grpc::ClientContext context;
    Prepare(&context, session_id);
    Check(mapping->GetSession(&context, request, &described), "GetSession");
  }
  const auto& stats = described.session().stats();

  v1::QueryRegionResponse answer;
  {
    v1::QueryRegionRequest request;
    request.set_session_id(session_id);
    auto* box = request.mutable_box();
    box->mutable_min()->set_x(-2);
    box->mutable_min()->set_y(-2);
    box->mutable_min()->set_z(0.9);
    box->mutable_max()->set_x(2);
    box->mutable_max()->set_y(2);
    box->mutable_max()->set_z(1.1);
    grpc::ClientContext context;
    Prepare(&context, session_id);
    Check(mapping->QueryRegion(&context, request, &answer), "QueryRegion");
  }

  std::string bad_request_code;
  {
    v1::QueryRegionRequest request;
    request.set_session_id("not-hex");
    v1::QueryRegionResponse ignored;
    grpc::ClientContext context;
    Prepare(&context, session_id);
    bad_request_code = StatusName(mapping->QueryRegion(&context, request, &ignored).error_code());
  }

  {
    v1::CloseSessionRequest request;
    request.set_session_id(session_id);
    v1::CloseSessionResponse closed;
    grpc::ClientContext context;
    Prepare(&context, session_id);
    Check(mapping->CloseSession(&context, request, &closed), "CloseSession");
  }

  std::ostringstream out;
  out << "{\"classes\": " << info.classes_size() << ", \"crf_iterations\": " << info.crf_iterations()
      << ", \"segment\": {\"width\": " << segmented.labels().width() << ", \"height\": " << segmented.labels().height()
      << ", \"labels\": [";
  bool first = true;
  for (int label : labels) {
    out << (first ? "" : ", ") << label;
    first = false;
  }
  out << "], \"sequence\": " << segmented.sequence() << "}"
      << ", \"created\": " << (created.session_id() == session_id ? "true" : "false")
      << ", \"integrated\": " << (integrated.integrated() ? "true" : "false")
      << ", \"points\": " << integrated.points_integrated()
      << ", \"query\": {\"voxel_count\": " << answer.voxel_count() << ", \"dominant\": \""
      << answer.dominant_class_name() << "\", \"confidence\": " << answer.dominant_confidence() << "}"
      << ", \"stream\": " << stream_json.str()
      << ", \"frames_integrated\": " << stats.frames_integrated()
      << ", \"has_bounds\": " << (stats.has_bounds() ? "true" : "false")
      << ", \"bounds_min_z\": " << stats.bounds().min().z() << ", \"bounds_max_z\": " << stats.bounds().max().z()
      << ", \"bad_request_code\": \"" << bad_request_code << "\", \"closed\": true}";
  std::cout << out.str() << std::endl;
  return 0;
}
